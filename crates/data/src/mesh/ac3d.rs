//! AC3D (`.ac`, FlightGear's models) and TORCS's `.acc` variant (vertices carry normals and
//! surfaces several texture coordinates). Objects nest through `kids`; each object's `rot`
//! (3x3, row-major, applied as `R v`) and `loc` place it in its parent. Polygons (surface type
//! 0) are fanned and TORCS's triangle strips (type 4) unrolled; lines (types 1 and 2) are
//! skipped. Blank lines inside vertex and reference lists are tolerated, and so is a `kids`
//! count larger than the objects left in the file (both occur in FlightGear's models). Each triangle's group is the name of the
//! nearest named object above it, for part labels.

use std::path::Path;

use motionkit_base::{Error, Result};

use super::TriangleMesh;

/// Read an AC3D file.
pub fn read_ac3d(path: &Path) -> Result<TriangleMesh> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, "read", e))?;
    read_ac3d_text(&String::from_utf8_lossy(&bytes), &path.display().to_string())
}

/// Parse AC3D text; `at` names the source in errors (`at:line`).
pub fn read_ac3d_text(text: &str, at: &str) -> Result<TriangleMesh> {
    let lines: Vec<&str> = text.lines().collect();
    if !lines.first().is_some_and(|l| l.starts_with("AC3D")) {
        return Err(Error::invalid(at, "not an AC3D file (no 'AC3D' header line)"));
    }
    let mut reader = Reader { lines, pos: 1, at, mesh: TriangleMesh::default() };
    let identity =
        Placement { rot: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]], loc: [0.0; 3] };
    while reader.pos < reader.lines.len() {
        let line = reader.lines[reader.pos].trim();
        if line.starts_with("OBJECT") {
            reader.object(&identity, "")?;
        } else {
            reader.pos += 1; // MATERIAL lines and blank lines
        }
    }
    Ok(reader.mesh)
}

/// An object's placement in the file's root frame: `p_root = rot * p + loc`.
#[derive(Clone, Copy)]
struct Placement {
    rot: [[f64; 3]; 3],
    loc: [f64; 3],
}

impl Placement {
    fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        std::array::from_fn(|r| (0..3).map(|c| self.rot[r][c] * p[c]).sum::<f64>() + self.loc[r])
    }

    /// This placement followed by a child's local `rot`/`loc`.
    fn then(&self, rot: [[f64; 3]; 3], loc: [f64; 3]) -> Placement {
        let r = std::array::from_fn(|i| {
            std::array::from_fn(|j| (0..3).map(|k| self.rot[i][k] * rot[k][j]).sum())
        });
        Placement { rot: r, loc: self.apply(loc) }
    }
}

/// A surface's vertex references.
enum Surface {
    Polygon(Vec<usize>),
    /// A triangle strip (TORCS `.acc`, type 4).
    Strip(Vec<usize>),
}

struct Reader<'a> {
    lines: Vec<&'a str>,
    pos: usize,
    at: &'a str,
    mesh: TriangleMesh,
}

impl<'a> Reader<'a> {
    fn error(&self, msg: impl std::fmt::Display) -> Error {
        Error::invalid(format!("{}:{}", self.at, self.pos + 1), msg)
    }

    fn numbers(&self, words: &[&str], count: usize, what: &str) -> Result<Vec<f64>> {
        if words.len() < count {
            return Err(self.error(format!("{what} needs {count} numbers")));
        }
        words[..count]
            .iter()
            .map(|w| {
                w.parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| self.error(format!("'{w}' is not a finite number")))
            })
            .collect()
    }

    /// Advance to the next non-blank line and return it.
    fn next_content(&mut self) -> Option<&'a str> {
        self.pos += 1;
        while self.lines.get(self.pos).is_some_and(|l| l.trim().is_empty()) {
            self.pos += 1;
        }
        self.lines.get(self.pos).copied()
    }

    fn count(&self, words: &[&str], what: &str) -> Result<usize> {
        words
            .get(1)
            .and_then(|w| w.parse().ok())
            .ok_or_else(|| self.error(format!("'{what}' needs a count")))
    }

    /// Read the object starting at the current `OBJECT` line, and its kids.
    fn object(&mut self, parent: &Placement, parent_name: &str) -> Result<()> {
        self.pos += 1;
        let mut name = parent_name.to_string();
        let mut rot = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        let mut loc = [0.0; 3];
        let mut local: Vec<[f64; 3]> = Vec::new();
        let mut polygons: Vec<Surface> = Vec::new();
        loop {
            let Some(line) = self.lines.get(self.pos) else {
                return Err(self.error("the file ends inside an OBJECT (no 'kids' line)"));
            };
            let words: Vec<&str> = line.split_whitespace().collect();
            match words.first().copied() {
                Some("name") => {
                    name = line.trim()["name".len()..].trim().trim_matches('"').to_string();
                    self.pos += 1;
                }
                Some("data") => self.pos += 2, // the next line is the data itself
                Some("rot") => {
                    let r = self.numbers(&words[1..], 9, "'rot'")?;
                    rot = std::array::from_fn(|i| std::array::from_fn(|j| r[i * 3 + j]));
                    self.pos += 1;
                }
                Some("loc") => {
                    let l = self.numbers(&words[1..], 3, "'loc'")?;
                    loc = [l[0], l[1], l[2]];
                    self.pos += 1;
                }
                Some("numvert") => {
                    let n = self.count(&words, "numvert")?;
                    for _ in 0..n {
                        let Some(v) = self.next_content() else {
                            return Err(self.error("the file ends inside a vertex list"));
                        };
                        let w: Vec<&str> = v.split_whitespace().collect();
                        let p = self.numbers(&w, 3, "a vertex")?;
                        local.push([p[0], p[1], p[2]]);
                    }
                    self.pos += 1;
                }
                Some("numsurf") => {
                    let n = self.count(&words, "numsurf")?;
                    self.pos += 1;
                    for _ in 0..n {
                        if let Some(p) = self.surface(local.len())? {
                            polygons.push(p);
                        }
                    }
                }
                Some("kids") => {
                    let kids = self.count(&words, "kids")?;
                    self.pos += 1;
                    let here = parent.then(rot, loc);
                    self.emit(&here, &local, &polygons, &name);
                    for _ in 0..kids {
                        while self.lines.get(self.pos).is_some_and(|l| l.trim().is_empty()) {
                            self.pos += 1;
                        }
                        if self.pos >= self.lines.len() {
                            break; // a `kids` count past the end of the file: keep what is there
                        }
                        if !self.lines[self.pos].trim_start().starts_with("OBJECT") {
                            return Err(self.error(format!("expected {kids} kid OBJECTs")));
                        }
                        self.object(&here, &name)?;
                    }
                    return Ok(());
                }
                _ => self.pos += 1, // texture, texrep, texoff, crease, url, subdiv, blank
            }
        }
    }

    /// Read one `SURF` block; `None` for a line.
    fn surface(&mut self, vertices: usize) -> Result<Option<Surface>> {
        let mut kind = 0u32;
        loop {
            let Some(line) = self.lines.get(self.pos) else {
                return Err(self.error("the file ends inside a surface"));
            };
            let words: Vec<&str> = line.split_whitespace().collect();
            match words.first().copied() {
                Some("SURF") => {
                    let flags = words.get(1).copied().unwrap_or("0");
                    let hex = flags.trim_start_matches("0x").trim_start_matches("0X");
                    kind = u32::from_str_radix(hex, 16)
                        .map_err(|_| self.error(format!("bad SURF flags '{flags}'")))?
                        & 0xf;
                    self.pos += 1;
                }
                Some("refs") => {
                    let n = self.count(&words, "refs")?;
                    let mut refs = Vec::with_capacity(n);
                    for _ in 0..n {
                        let index = self
                            .next_content()
                            .and_then(|l| l.split_whitespace().next())
                            .and_then(|w| w.parse::<usize>().ok())
                            .ok_or_else(|| {
                                self.error("a surface reference needs a vertex index")
                            })?;
                        if index >= vertices {
                            return Err(self.error(format!(
                                "surface references vertex {index} of an object with {vertices}"
                            )));
                        }
                        refs.push(index);
                    }
                    self.pos += 1;
                    if refs.len() < 3 {
                        return Ok(None);
                    }
                    return Ok(match kind {
                        0 => Some(Surface::Polygon(refs)),
                        4 => Some(Surface::Strip(refs)),
                        _ => None,
                    });
                }
                _ => self.pos += 1, // mat
            }
        }
    }

    fn emit(&mut self, place: &Placement, local: &[[f64; 3]], polygons: &[Surface], name: &str) {
        if polygons.is_empty() {
            return;
        }
        let base = self.mesh.vertices.len() as u32;
        for &p in local {
            self.mesh.vertices.push(place.apply(p).map(|c| c as f32));
        }
        let group = match self.mesh.groups.iter().position(|g| g == name) {
            Some(i) => i,
            None => {
                self.mesh.groups.push(name.to_string());
                self.mesh.groups.len() - 1
            }
        } as u32;
        for surface in polygons {
            let triangles: Vec<[usize; 3]> = match surface {
                Surface::Polygon(p) => (1..p.len() - 1).map(|j| [p[0], p[j], p[j + 1]]).collect(),
                Surface::Strip(p) => (0..p.len() - 2)
                    .map(|j| {
                        if j % 2 == 0 {
                            [p[j], p[j + 1], p[j + 2]]
                        } else {
                            [p[j + 1], p[j], p[j + 2]]
                        }
                    })
                    .collect(),
            };
            for t in triangles {
                self.mesh.triangles.push(t.map(|i| base + i as u32));
                self.mesh.triangle_groups.push(group);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SAMPLE: &str = "AC3Db\nMATERIAL \"m\" rgb 1 1 1 amb 1 1 1 emis 0 0 0 spec 0 0 0 shi 0 trans 0\nOBJECT world\nkids 2\nOBJECT poly\nname \"body\"\ndata 4\nabcd\nloc 10 0 0\nnumvert 4\n0 0 0 0 1 0\n1 0 0 0 1 0\n1 1 0 0 1 0\n0 1 0 0 1 0\nnumsurf 2\nSURF 0x20\nmat 0\nrefs 4\n0 0 0 0 0\n1 1 0 1 0\n2 1 1 1 1\n3 0 1 0 1\nSURF 0x02\nmat 0\nrefs 2\n0 0 0\n1 0 0\nkids 1\nOBJECT poly\nrot 0 -1 0 1 0 0 0 0 1\nnumvert 3\n1 0 0\n0 1 0\n0 0 1\nnumsurf 1\nSURF 0x10\nrefs 3\n0 0 0\n1 0 0\n2 0 0\nkids 0\nOBJECT poly\nname \"wheel\"\nnumvert 3\n0 0 0\n0 0 1\n0 1 1\nnumsurf 1\nSURF 0x0\nrefs 3\n0 0 0\n1 0 0\n2 0 0\nkids 0\n";

    #[test]
    fn ac3d_hierarchy_places_kids_and_names_parts() {
        let m = read_ac3d_text(SAMPLE, "t.ac").unwrap();
        // body quad (2 triangles; the line surface skipped), its unnamed kid, the wheel
        assert_eq!(m.triangles.len(), 4);
        assert_eq!(m.groups, vec!["body", "wheel"]);
        assert_eq!(m.triangle_groups, vec![0, 0, 0, 1]);
        // body is moved by loc; its kid inherits loc and is rotated 90 degrees about z
        assert_eq!(m.vertices[1], [11.0, 0.0, 0.0]);
        assert_eq!(m.vertices[4], [10.0, 1.0, 0.0]);
        assert_eq!(m.vertices[5], [9.0, 0.0, 0.0]);
    }

    #[test]
    fn torcs_triangle_strips_unroll_and_blank_lines_are_tolerated() {
        let text = "AC3Db\nOBJECT poly\nname \"s\"\nnumvert 5\n0 0 0 0 0 1\n1 0 0 0 0 1\n\n0 1 0 0 0 1\n1 1 0 0 0 1\n0 2 0 0 0 1\nnumsurf 1\nSURF 0x34\nmat 0\nrefs 5\n0 0 0 0 0\n\n1 0 0 0 0\n2 0 0 0 0\n3 0 0 0 0\n4 0 0 0 0\nkids 0\n";
        let m = read_ac3d_text(text, "car.acc").unwrap();
        assert_eq!(m.triangles, vec![[0, 1, 2], [2, 1, 3], [2, 3, 4]]);
    }

    #[test]
    fn bad_ac3d_files_name_the_line() {
        let err = |t: &str| read_ac3d_text(t, "x.ac").unwrap_err().to_string();
        assert!(err("solid\n").contains("not an AC3D file"));
        assert!(err("AC3Db\nOBJECT poly\nnumvert 1\n0 0\n").contains("x.ac:4"));
        assert!(
            err(
                "AC3Db\nOBJECT poly\nnumvert 1\n0 0 0\nnumsurf 1\nSURF 0x0\nrefs 3\n0 0 0\n1 0 0\n"
            )
            .contains("references vertex 1")
        );
        assert!(err("AC3Db\nOBJECT poly\nnumvert 0\n").contains("ends inside an OBJECT"));
    }
}

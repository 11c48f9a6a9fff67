//! PLY meshes and point clouds, read in all three encodings (ascii, binary little and big
//! endian).

use std::path::Path;

use motionkit_base::{Error, Result};

use super::TriangleMesh;
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum PlyEncoding {
    Ascii,
    LittleEndian,
    BigEndian,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum PlyScalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl PlyScalar {
    fn parse(name: &str) -> Option<PlyScalar> {
        Some(match name {
            "char" | "int8" => PlyScalar::I8,
            "uchar" | "uint8" => PlyScalar::U8,
            "short" | "int16" => PlyScalar::I16,
            "ushort" | "uint16" => PlyScalar::U16,
            "int" | "int32" => PlyScalar::I32,
            "uint" | "uint32" => PlyScalar::U32,
            "float" | "float32" => PlyScalar::F32,
            "double" | "float64" => PlyScalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            PlyScalar::I8 | PlyScalar::U8 => 1,
            PlyScalar::I16 | PlyScalar::U16 => 2,
            PlyScalar::I32 | PlyScalar::U32 | PlyScalar::F32 => 4,
            PlyScalar::F64 => 8,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
enum PlyProperty {
    Scalar { name: String, kind: PlyScalar },
    List { name: String, count: PlyScalar, item: PlyScalar },
}

#[derive(Clone, Debug, PartialEq)]
struct PlyElement {
    name: String,
    count: usize,
    properties: Vec<PlyProperty>,
}

/// Reads the values of a PLY body one scalar at a time.
struct PlyBody<'a> {
    bytes: &'a [u8],
    pos: usize,
    encoding: PlyEncoding,
    at: &'a str,
}

impl PlyBody<'_> {
    fn next(&mut self, kind: PlyScalar) -> Result<f64> {
        if self.encoding == PlyEncoding::Ascii {
            while self.pos < self.bytes.len() && self.bytes[self.pos].is_ascii_whitespace() {
                self.pos += 1;
            }
            let start = self.pos;
            while self.pos < self.bytes.len() && !self.bytes[self.pos].is_ascii_whitespace() {
                self.pos += 1;
            }
            let word = std::str::from_utf8(&self.bytes[start..self.pos]).unwrap_or("");
            return word.parse::<f64>().map_err(|_| {
                Error::invalid(
                    self.at,
                    if word.is_empty() {
                        "the body ends before the header's element counts are read".to_string()
                    } else {
                        format!("'{word}' is not a number")
                    },
                )
            });
        }
        let n = kind.size();
        let Some(raw) = self.bytes.get(self.pos..self.pos + n) else {
            return Err(Error::invalid(
                self.at,
                "the body ends before the header's element counts are read",
            ));
        };
        self.pos += n;
        let mut b = [0u8; 8];
        b[..n].copy_from_slice(raw);
        if self.encoding == PlyEncoding::BigEndian {
            b[..n].reverse();
        }
        Ok(match kind {
            PlyScalar::I8 => b[0] as i8 as f64,
            PlyScalar::U8 => b[0] as f64,
            PlyScalar::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
            PlyScalar::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
            PlyScalar::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            PlyScalar::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            PlyScalar::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            PlyScalar::F64 => f64::from_le_bytes(b),
        })
    }
}

fn ply_header(text: &str, at: &str) -> Result<(PlyEncoding, Vec<PlyElement>, usize)> {
    let mut lines = text.split_inclusive('\n');
    let mut offset = 0;
    let mut line_no = 0;
    let mut encoding = None;
    let mut elements: Vec<PlyElement> = Vec::new();
    let mut ended = false;
    for line in lines.by_ref() {
        offset += line.len();
        line_no += 1;
        let words: Vec<&str> = line.split_whitespace().collect();
        let here = format!("{at}:{line_no}");
        match words.as_slice() {
            ["ply"] if line_no == 1 => {}
            _ if line_no == 1 => return Err(Error::invalid(at, "not a PLY file (no 'ply' line)")),
            ["format", f, _] => {
                encoding = Some(match *f {
                    "ascii" => PlyEncoding::Ascii,
                    "binary_little_endian" => PlyEncoding::LittleEndian,
                    "binary_big_endian" => PlyEncoding::BigEndian,
                    _ => return Err(Error::invalid(here, format!("unknown format '{f}'"))),
                })
            }
            ["comment", ..] | ["obj_info", ..] | [] => {}
            ["element", name, count] => elements.push(PlyElement {
                name: name.to_string(),
                count: count.parse().map_err(|_| {
                    Error::invalid(&here, format!("element count '{count}' is not a number"))
                })?,
                properties: Vec::new(),
            }),
            ["property", "list", c, i, name] => {
                let (Some(count), Some(item)) = (PlyScalar::parse(c), PlyScalar::parse(i)) else {
                    return Err(Error::invalid(here, format!("unknown list types '{c} {i}'")));
                };
                let Some(e) = elements.last_mut() else {
                    return Err(Error::invalid(here, "property before any element"));
                };
                e.properties.push(PlyProperty::List { name: name.to_string(), count, item });
            }
            ["property", kind, name] => {
                let Some(kind) = PlyScalar::parse(kind) else {
                    return Err(Error::invalid(here, format!("unknown property type '{kind}'")));
                };
                let Some(e) = elements.last_mut() else {
                    return Err(Error::invalid(here, "property before any element"));
                };
                e.properties.push(PlyProperty::Scalar { name: name.to_string(), kind });
            }
            ["end_header"] => {
                ended = true;
                break;
            }
            _ => {
                return Err(Error::invalid(
                    here,
                    format!("unexpected header line '{}'", line.trim()),
                ));
            }
        }
    }
    if !ended {
        return Err(Error::invalid(at, "no 'end_header' line"));
    }
    let encoding = encoding.ok_or_else(|| Error::invalid(at, "no 'format' line"))?;
    Ok((encoding, elements, offset))
}

/// Read a PLY mesh or point cloud: element `vertex` with properties `x`, `y`, `z` (any
/// scalar type; other properties skipped) and, if present, element `face` with a list
/// property `vertex_indices` (or `vertex_index`); other elements are skipped.
pub fn read_ply(path: &Path) -> Result<TriangleMesh> {
    let at = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, "read", e))?;
    let head_len = bytes.windows(10).position(|w| w == b"end_header").map_or(bytes.len(), |p| {
        p + bytes[p..].iter().position(|&b| b == b'\n').map_or(bytes.len() - p, |n| n + 1)
    });
    let text = String::from_utf8_lossy(&bytes[..head_len]);
    let (encoding, elements, offset) = ply_header(&text, &at)?;
    let mut body = PlyBody { bytes: &bytes, pos: offset, encoding, at: &at };
    let mut mesh = TriangleMesh::default();
    let mut saw_vertex = false;
    for e in &elements {
        let xyz: Vec<Option<usize>> = ["x", "y", "z"]
            .iter()
            .map(|n| {
                e.properties
                    .iter()
                    .position(|p| matches!(p, PlyProperty::Scalar { name, .. } if name == n))
            })
            .collect();
        if e.name == "vertex" {
            saw_vertex = true;
            if xyz.iter().any(Option::is_none) {
                return Err(Error::invalid(&at, "element 'vertex' lacks property x, y or z"));
            }
        }
        for _ in 0..e.count {
            let mut v = [0f32; 3];
            for (k, p) in e.properties.iter().enumerate() {
                match p {
                    PlyProperty::Scalar { kind, .. } => {
                        let value = body.next(*kind)?;
                        if let Some(axis) = xyz.iter().position(|&i| i == Some(k)) {
                            v[axis] = value as f32;
                        }
                    }
                    PlyProperty::List { name, count, item } => {
                        let n = body.next(*count)? as usize;
                        let mut idx = Vec::with_capacity(n);
                        for _ in 0..n {
                            idx.push(body.next(*item)?);
                        }
                        let is_face = e.name == "face"
                            && (name == "vertex_indices" || name == "vertex_index");
                        if is_face {
                            for j in 1..n.saturating_sub(1) {
                                mesh.triangles.push([
                                    idx[0] as u32,
                                    idx[j] as u32,
                                    idx[j + 1] as u32,
                                ]);
                            }
                        }
                    }
                }
            }
            if e.name == "vertex" {
                if !v.iter().all(|c| c.is_finite()) {
                    return Err(Error::invalid(
                        &at,
                        format!("vertex {} is not finite", mesh.vertices.len()),
                    ));
                }
                mesh.vertices.push(v);
            }
        }
    }
    if !saw_vertex {
        return Err(Error::invalid(&at, "no element 'vertex'"));
    }
    super::check_indices(&mesh, &at)?;
    Ok(mesh)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::write_ply;

    fn temp(name: &str, bytes: &[u8]) -> motionkit_base::fs::ScratchPath {
        motionkit_base::fs::ScratchPath::file("motionkit-ply", name, bytes).unwrap()
    }

    #[test]
    fn ply_round_trips_binary_and_reads_ascii_and_big_endian() {
        let v = [0.0f32, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 1.0, 0.5];
        let p = temp("a.ply", b"");
        write_ply(&p, &v, Some(&[9; 12]), &[0, 1, 2, 0, 2, 3]).unwrap();
        let m = read_ply(&p).unwrap();
        assert_eq!(m.vertices[3], [0.0, 1.0, 0.5]);
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);

        let ascii = b"ply\nformat ascii 1.0\ncomment x\nelement vertex 4\nproperty double x\nproperty double y\nproperty double z\nproperty uchar red\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0 1\n1 0 0 1\n1 1 0 1\n0 1 0.5 1\n4 0 1 2 3\n";
        let m = read_ply(&temp("b.ply", ascii)).unwrap();
        assert_eq!(m.vertices[3], [0.0, 1.0, 0.5]);
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);

        let mut big = b"ply\nformat binary_big_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n".to_vec();
        for c in [1.5f32, -2.0, 3.25] {
            big.extend(c.to_be_bytes());
        }
        assert_eq!(read_ply(&temp("c.ply", &big)).unwrap().vertices, vec![[1.5, -2.0, 3.25]]);
    }

    #[test]
    fn bad_ply_files_say_what_is_wrong() {
        let err = |b: &[u8]| read_ply(&temp("bad.ply", b)).unwrap_err().to_string();
        assert!(err(b"solid x\n").contains("not a PLY file"));
        assert!(err(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n").contains("ends before"));
        assert!(
            err(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\n0\n")
                .contains("x, y or z")
        );
        assert!(err(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 a 0\n").contains("'a' is not a number"));
        assert!(err(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n3 0 1 2\n").contains("indexes past"));
    }
}

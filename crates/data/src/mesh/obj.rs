//! Wavefront OBJ: `v` positions and `f` polygons (1-based or negative indices, `v/vt/vn`
//! forms), with `g`/`o` groups and `usemtl` materials as part labels. Texture coordinates,
//! normals, lines (and `f` lines of fewer than three vertices) and the material library itself are not needed for geometry and are skipped.

use std::path::Path;

use motionkit_base::{Error, Result};

use super::TriangleMesh;

/// Read an OBJ file.
pub fn read_obj(path: &Path) -> Result<TriangleMesh> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, "read", e))?;
    read_obj_text(&String::from_utf8_lossy(&bytes), &path.display().to_string())
}

/// Parse OBJ text; `at` names the source in errors (`at:line`).
///
/// Part labels: the `g`/`o` names when the file has two or more, else the `usemtl` materials
/// when it has two or more, else one group.
pub fn read_obj_text(text: &str, at: &str) -> Result<TriangleMesh> {
    let mut mesh = TriangleMesh::default();
    let mut group_names: Vec<String> = vec![String::new()];
    let mut material_names: Vec<String> = vec![String::new()];
    let (mut group, mut material) = (0usize, 0usize);
    let mut labels: Vec<(usize, usize)> = Vec::new();
    let intern = |names: &mut Vec<String>, name: &str| match names.iter().position(|n| n == name) {
        Some(i) => i,
        None => {
            names.push(name.to_string());
            names.len() - 1
        }
    };
    for (line_no, line) in text.lines().enumerate() {
        let here = || format!("{at}:{}", line_no + 1);
        let mut words = line.split_whitespace();
        match words.next() {
            Some("v") => {
                let mut p = [0f32; 3];
                for c in &mut p {
                    let word = words.next().ok_or_else(|| {
                        Error::invalid(here(), "a 'v' line needs three coordinates")
                    })?;
                    *c = word.parse::<f32>().ok().filter(|x| x.is_finite()).ok_or_else(|| {
                        Error::invalid(here(), format!("'{word}' is not a finite number"))
                    })?;
                }
                mesh.vertices.push(p);
            }
            Some("f") => {
                let mut idx = Vec::with_capacity(4);
                for word in words {
                    let first = word.split('/').next().unwrap_or("");
                    let i: i64 = first.parse().map_err(|_| {
                        Error::invalid(here(), format!("face index '{word}' is not a number"))
                    })?;
                    let n = mesh.vertices.len() as i64;
                    let resolved = if i > 0 { i - 1 } else { n + i };
                    if i == 0 || resolved < 0 || resolved >= n {
                        return Err(Error::invalid(
                            here(),
                            format!("face index {i} is outside the {n} vertices read so far"),
                        ));
                    }
                    idx.push(resolved as u32);
                }
                // faces of one or two vertices are points and edges: no surface to keep
                for j in 1..idx.len().saturating_sub(1) {
                    mesh.triangles.push([idx[0], idx[j], idx[j + 1]]);
                    labels.push((group, material));
                }
            }
            Some("g") | Some("o") => {
                let name: Vec<&str> = words.collect();
                group = intern(&mut group_names, &name.join(" "));
            }
            Some("usemtl") => {
                let name: Vec<&str> = words.collect();
                material = intern(&mut material_names, &name.join(" "));
            }
            _ => {}
        }
    }
    // each triangle's label: its group, or its material when the file has one group only
    let distinct = |labels: &[usize]| {
        let mut used = labels.to_vec();
        used.sort_unstable();
        used.dedup();
        used
    };
    let by_group: Vec<usize> = labels.iter().map(|l| l.0).collect();
    let by_material: Vec<usize> = labels.iter().map(|l| l.1).collect();
    let (groups, materials) = (distinct(&by_group), distinct(&by_material));
    let (names, used, per_triangle) = if groups.len() >= 2 || materials.len() < 2 {
        (&group_names, groups, by_group)
    } else {
        (&material_names, materials, by_material)
    };
    mesh.groups = used.iter().map(|&i| names[i].clone()).collect();
    mesh.triangle_groups =
        per_triangle.iter().map(|l| used.binary_search(l).expect("label is used") as u32).collect();
    Ok(mesh)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn obj_faces_fan_with_negative_indices_and_groups_become_parts() {
        let text = "# cube corner\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\ng seat\nusemtl wood\nf 1/1/1 2/2/2 3/3/3 4/4/4\ng leg\nf -4 -3 -1\n";
        let m = read_obj_text(text, "t.obj").unwrap();
        assert_eq!(m.vertices.len(), 4);
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3], [0, 1, 3]]);
        assert_eq!(m.groups, vec!["seat", "leg"]);
        assert_eq!(m.triangle_groups, vec![0, 0, 1]);
        // one group but two materials: materials label the parts
        let text = "v 0 0 0\nv 1 0 0\nv 1 1 0\no chair\nusemtl a\nf 1 2 3\nusemtl b\nf 3 2 1\n";
        let m = read_obj_text(text, "t.obj").unwrap();
        assert_eq!(m.groups, vec!["a", "b"]);
        assert_eq!(m.group_of(1), Some("b"));
    }

    #[test]
    fn bad_obj_lines_name_the_line() {
        let err = |t: &str| read_obj_text(t, "x.obj").unwrap_err().to_string();
        assert!(err("v 0 0\n").contains("x.obj:1"));
        assert!(err("v 0 0 nan\n").contains("not a finite number"));
        assert!(err("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n").contains("x.obj:4"));
        // an edge written as a face is skipped, so a file of edges has no faces
        let mut edges = read_obj_text("v 0 0 0\nv 1 0 0\nf 1 2\n", "e.obj").unwrap();
        assert!(edges.triangles.is_empty());
        assert!(edges.clean("e.obj").unwrap_err().to_string().contains("no faces"));
    }
}

//! Triangle meshes and point clouds as files: Wavefront OBJ and binary little-endian PLY
//! (written atomically).

use std::path::Path;

use motionkit_base::Result;

/// Write an OBJ file of `vertices` `[V, 3]` and 0-based `faces` `[F, 3]`.
pub fn write_obj(path: &Path, vertices: &[f32], faces: &[u32]) -> Result<()> {
    let mut s = String::with_capacity(vertices.len() * 12 + faces.len() * 8);
    s.push_str("# written by motionkit\n");
    for v in vertices.chunks_exact(3) {
        s.push_str(&format!("v {:.6} {:.6} {:.6}\n", v[0], v[1], v[2]));
    }
    for f in faces.chunks_exact(3) {
        s.push_str(&format!("f {} {} {}\n", f[0] + 1, f[1] + 1, f[2] + 1));
    }
    motionkit_base::fs::write_atomic(path, s.as_bytes())
}

/// Write a binary PLY of `vertices` `[V, 3]`, optional per-vertex RGB colours and optional
/// triangles (an empty `faces` writes a point cloud).
pub fn write_ply(
    path: &Path,
    vertices: &[f32],
    colors: Option<&[u8]>,
    faces: &[u32],
) -> Result<()> {
    let n = vertices.len() / 3;
    let mut header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by motionkit\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\n"
    );
    if colors.is_some() {
        header.push_str("property uchar red\nproperty uchar green\nproperty uchar blue\n");
    }
    if !faces.is_empty() {
        header.push_str(&format!(
            "element face {}\nproperty list uchar int vertex_indices\n",
            faces.len() / 3
        ));
    }
    header.push_str("end_header\n");
    let mut out = header.into_bytes();
    for i in 0..n {
        for a in 0..3 {
            out.extend(vertices[i * 3 + a].to_le_bytes());
        }
        if let Some(c) = colors {
            out.extend(&c[i * 3..i * 3 + 3]);
        }
    }
    for f in faces.chunks_exact(3) {
        out.push(3);
        for v in f {
            out.extend((*v as i32).to_le_bytes());
        }
    }
    motionkit_base::fs::write_atomic(path, &out)
}

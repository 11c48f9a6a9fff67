//! Triangle meshes and point clouds as files.
//!
//! Read: PLY (ascii, binary little and big endian; [`read_ply`]), Wavefront OBJ with `g`/`o`
//! groups and `usemtl` materials ([`read_obj`]), AC3D `.ac` and TORCS's `.acc` variant with
//! its object hierarchy ([`read_ac3d`]) and OFF ([`read_off`]); [`read_mesh`] picks by
//! extension. Polygons are fanned into triangles. Written (atomically): OBJ and binary
//! little-endian PLY.
//!
//! Groups: OBJ groups (or materials where a file has no groups) and AC3D object names become
//! [`TriangleMesh::groups`], one label per triangle, for part labels.

mod ac3d;
mod obj;
mod off;
mod ply;

use std::path::Path;

use motionkit_base::{Error, Result};

pub use ac3d::{read_ac3d, read_ac3d_text};
pub use obj::{read_obj, read_obj_text};
pub use off::{read_off, read_off_text};
pub use ply::read_ply;

/// A mesh or point cloud read from a file: vertices and triangles (polygons fanned; empty for
/// a point cloud), and optionally a group (part) per triangle.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriangleMesh {
    pub vertices: Vec<[f32; 3]>,
    pub triangles: Vec<[u32; 3]>,
    /// Group names; empty when the file has none.
    pub groups: Vec<String>,
    /// Index into `groups` of each triangle (empty when `groups` is).
    pub triangle_groups: Vec<u32>,
}

/// What [`TriangleMesh::clean`] removed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct CleanReport {
    /// Triangles with a repeated vertex or (near) zero area.
    pub degenerate_triangles: usize,
}

impl TriangleMesh {
    /// The group name of triangle `t` (None for meshes without groups).
    pub fn group_of(&self, t: usize) -> Option<&str> {
        self.triangle_groups.get(t).map(|&g| self.groups[g as usize].as_str())
    }

    /// Drop degenerate triangles (a repeated index or area under 1e-12 of the squared bounding
    /// diagonal) and fail when no triangle is left: `at` names the file in the error.
    pub fn clean(&mut self, at: &str) -> Result<CleanReport> {
        if self.triangles.is_empty() {
            return Err(Error::invalid(at, "the mesh has no faces (a point cloud is not a mesh)"));
        }
        let (lo, hi) = self.bounds();
        let diag2: f64 = (0..3).map(|k| (hi[k] - lo[k]).powi(2)).sum();
        let v = |i: u32| self.vertices[i as usize].map(f64::from);
        let keep: Vec<bool> = self
            .triangles
            .iter()
            .map(|t| {
                if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] {
                    return false;
                }
                let (a, b, c) = (v(t[0]), v(t[1]), v(t[2]));
                let e1 = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
                let e2 = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
                let n = [
                    e1[1] * e2[2] - e1[2] * e2[1],
                    e1[2] * e2[0] - e1[0] * e2[2],
                    e1[0] * e2[1] - e1[1] * e2[0],
                ];
                (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt() * 0.5 > 1e-12 * diag2
            })
            .collect();
        let removed = keep.iter().filter(|k| !**k).count();
        if removed == self.triangles.len() {
            return Err(Error::invalid(at, "every triangle of the mesh is degenerate"));
        }
        let mut k = keep.iter();
        self.triangles.retain(|_| *k.next().unwrap());
        if !self.triangle_groups.is_empty() {
            let mut k = keep.iter();
            self.triangle_groups.retain(|_| *k.next().unwrap());
        }
        Ok(CleanReport { degenerate_triangles: removed })
    }

    /// Axis-aligned bounds `(min, max)` of the vertices used by triangles (of all vertices for
    /// a point cloud); zeros for an empty mesh.
    pub fn bounds(&self) -> ([f64; 3], [f64; 3]) {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        let mut add = |p: [f32; 3]| {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k] as f64);
                hi[k] = hi[k].max(p[k] as f64);
            }
        };
        if self.triangles.is_empty() {
            self.vertices.iter().for_each(|&p| add(p));
        } else {
            self.triangles.iter().flatten().for_each(|&i| add(self.vertices[i as usize]));
        }
        if lo[0] > hi[0] { ([0.0; 3], [0.0; 3]) } else { (lo, hi) }
    }

    /// Append `other` (vertices, triangles and groups, merged by name).
    pub fn append(&mut self, other: &TriangleMesh) {
        let base = self.vertices.len() as u32;
        let had_groups = !self.groups.is_empty() || self.triangles.is_empty();
        self.vertices.extend_from_slice(&other.vertices);
        let first_new = self.triangles.len();
        self.triangles.extend(other.triangles.iter().map(|t| t.map(|i| i + base)));
        if other.groups.is_empty() && !had_groups {
            return;
        }
        if !had_groups {
            self.groups.push(String::new());
            self.triangle_groups = vec![0; first_new];
        }
        for t in 0..other.triangles.len() {
            let name =
                other.groups.get(other.triangle_groups.get(t).copied().unwrap_or(0) as usize);
            let name = name.map_or("", String::as_str);
            let id = match self.groups.iter().position(|g| g == name) {
                Some(i) => i,
                None => {
                    self.groups.push(name.to_string());
                    self.groups.len() - 1
                }
            };
            self.triangle_groups.push(id as u32);
        }
    }
}

/// The mesh formats [`read_mesh`] knows, by file extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MeshFormat {
    Ply,
    Obj,
    Ac3d,
    Off,
}

impl MeshFormat {
    /// By extension (case-insensitive): `ply`, `obj`, `ac`/`acc`, `off`.
    pub fn of(path: &Path) -> Option<MeshFormat> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        Some(match ext.as_str() {
            "ply" => MeshFormat::Ply,
            "obj" => MeshFormat::Obj,
            "ac" | "acc" => MeshFormat::Ac3d,
            "off" => MeshFormat::Off,
            _ => return None,
        })
    }
}

/// Read a mesh in the format its extension names.
pub fn read_mesh(path: &Path) -> Result<TriangleMesh> {
    match MeshFormat::of(path) {
        Some(MeshFormat::Ply) => read_ply(path),
        Some(MeshFormat::Obj) => read_obj(path),
        Some(MeshFormat::Ac3d) => read_ac3d(path),
        Some(MeshFormat::Off) => read_off(path),
        None => Err(Error::invalid(
            path.display(),
            "unknown mesh format (expected .ply, .obj, .ac, .acc or .off)",
        )),
    }
}

/// Check every triangle index is below the vertex count.
fn check_indices(mesh: &TriangleMesh, at: &str) -> Result<()> {
    let n = mesh.vertices.len() as u32;
    if let Some(t) = mesh.triangles.iter().find(|t| t.iter().any(|&i| i >= n)) {
        return Err(Error::invalid(at, format!("face {t:?} indexes past the {n} vertices")));
    }
    Ok(())
}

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

//! NOCS: the canonical frame every object of a category shares.
//!
//! The rule (written down once, used by every category):
//! 1. rotate the mesh so that the category's *up* axis becomes +Y and its *forward* axis
//!    (the direction the object faces: a chair's seat front, a car's or airplane's nose)
//!    becomes +Z; +X = Y x Z completes a right-handed frame;
//! 2. translate the centre of the axis-aligned bounding box to (0.5, 0.5, 0.5);
//! 3. scale uniformly so the bounding box's diagonal is 1.
//!
//! The object then lies inside the unit cube `[0, 1]^3`, where TPointNet++'s sigmoid output
//! lives. The source axes of each category are in [`AxisRule`]'s constructors.

use serde::{Deserialize, Serialize};

use crate::mesh::TriangleMesh;

/// A signed coordinate axis of a mesh file's frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SignedAxis {
    #[serde(rename = "+x")]
    PosX,
    #[serde(rename = "-x")]
    NegX,
    #[serde(rename = "+y")]
    PosY,
    #[serde(rename = "-y")]
    NegY,
    #[serde(rename = "+z")]
    PosZ,
    #[serde(rename = "-z")]
    NegZ,
}

impl SignedAxis {
    pub fn vector(self) -> [f64; 3] {
        match self {
            SignedAxis::PosX => [1.0, 0.0, 0.0],
            SignedAxis::NegX => [-1.0, 0.0, 0.0],
            SignedAxis::PosY => [0.0, 1.0, 0.0],
            SignedAxis::NegY => [0.0, -1.0, 0.0],
            SignedAxis::PosZ => [0.0, 0.0, 1.0],
            SignedAxis::NegZ => [0.0, 0.0, -1.0],
        }
    }

    /// Parse `+x`, `-y`, `z` (sign optional, meaning +).
    pub fn parse(s: &str) -> Option<SignedAxis> {
        Some(match s.trim().to_ascii_lowercase().as_str() {
            "+x" | "x" => SignedAxis::PosX,
            "-x" => SignedAxis::NegX,
            "+y" | "y" => SignedAxis::PosY,
            "-y" => SignedAxis::NegY,
            "+z" | "z" => SignedAxis::PosZ,
            "-z" => SignedAxis::NegZ,
            _ => return None,
        })
    }
}

/// Which source axes are up and forward.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct AxisRule {
    pub up: SignedAxis,
    pub forward: SignedAxis,
}

impl AxisRule {
    /// Sweet Home 3D catalog models (after the catalog's `modelRotation`): +Y up, the front
    /// toward +Z (the wizard's front view looks along -Z).
    pub const SWEET_HOME_3D: AxisRule =
        AxisRule { up: SignedAxis::PosY, forward: SignedAxis::PosZ };
    /// FlightGear aircraft as stored in `.ac` (AC3D's Y-up convention; FlightGear's loader
    /// turns them Z-up): +Y up, +X toward the tail, so the nose is -X.
    pub const FLIGHTGEAR: AxisRule = AxisRule { up: SignedAxis::PosY, forward: SignedAxis::NegX };
    /// TORCS cars as stored in `.acc` (AC3D's Y-up convention; the game converts to Z-up on
    /// load): +Y up, the nose toward +X.
    pub const TORCS: AxisRule = AxisRule { up: SignedAxis::PosY, forward: SignedAxis::PosX };

    /// `Err` when up and forward are the same or opposite axes.
    pub fn validate(&self) -> Result<(), String> {
        let (u, f) = (self.up.vector(), self.forward.vector());
        if (0..3).map(|k| u[k] * f[k]).sum::<f64>() != 0.0 {
            return Err(format!(
                "up {:?} and forward {:?} must be different axes",
                self.up, self.forward
            ));
        }
        Ok(())
    }

    /// The rotation (rows = NOCS axes in source coordinates) taking source to NOCS axes.
    pub fn rotation(&self) -> [[f64; 3]; 3] {
        let y = self.up.vector();
        let z = self.forward.vector();
        let x = [y[1] * z[2] - y[2] * z[1], y[2] * z[0] - y[0] * z[2], y[0] * z[1] - y[1] * z[0]];
        [x, y, z]
    }
}

/// The similarity that maps a source mesh into NOCS: `nocs = scale * R p + offset`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct NocsTransform {
    pub rotation: [[f64; 3]; 3],
    pub scale: f64,
    pub offset: [f64; 3],
}

impl NocsTransform {
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        std::array::from_fn(|i| {
            self.scale * (r[i][0] * p[0] + r[i][1] * p[1] + r[i][2] * p[2]) + self.offset[i]
        })
    }
}

/// The NOCS transform of `mesh` under `axes` (the mesh must have a non-empty, non-flat
/// bounding box; `None` otherwise).
pub fn nocs_transform(mesh: &TriangleMesh, axes: AxisRule) -> Option<NocsTransform> {
    let rotation = axes.rotation();
    let unit = NocsTransform { rotation, scale: 1.0, offset: [0.0; 3] };
    let rotated = TriangleMesh { vertices: rotate(mesh, &unit), ..mesh.clone() };
    let (lo, hi) = rotated.bounds();
    let diagonal = (0..3).map(|k| (hi[k] - lo[k]).powi(2)).sum::<f64>().sqrt();
    if diagonal.is_nan() || diagonal <= 1e-12 {
        return None;
    }
    let scale = 1.0 / diagonal;
    let offset = std::array::from_fn(|k| 0.5 - scale * 0.5 * (lo[k] + hi[k]));
    Some(NocsTransform { rotation, scale, offset })
}

fn rotate(mesh: &TriangleMesh, t: &NocsTransform) -> Vec<[f32; 3]> {
    mesh.vertices.iter().map(|p| t.apply(p.map(f64::from)).map(|c| c as f32)).collect()
}

/// `mesh` in NOCS (vertices transformed; triangles and groups kept).
pub fn to_nocs(mesh: &TriangleMesh, t: &NocsTransform) -> TriangleMesh {
    TriangleMesh { vertices: rotate(mesh, t), ..mesh.clone() }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nocs_puts_up_on_y_forward_on_z_and_fits_the_unit_diagonal() {
        // a box 4 long in -x (nose), 1 wide in y, 2 tall in z: nose -x, up +z
        let mut mesh = TriangleMesh::default();
        for &x in &[-3.0f32, 1.0] {
            for &y in &[-0.5f32, 0.5] {
                for &z in &[0.0f32, 2.0] {
                    mesh.vertices.push([x, y, z]);
                }
            }
        }
        mesh.triangles = vec![[0, 1, 2], [5, 6, 7]];
        let t = nocs_transform(&mesh, AxisRule { up: SignedAxis::PosZ, forward: SignedAxis::NegX })
            .unwrap();
        let m = to_nocs(&mesh, &t);
        let (lo, hi) = m.bounds();
        let ext: Vec<f64> = (0..3).map(|k| hi[k] - lo[k]).collect();
        let d = (ext.iter().map(|e| e * e).sum::<f64>()).sqrt();
        assert!((d - 1.0).abs() < 1e-6);
        // height (source z) is now y, length (source x) is z, width is x
        assert!((ext[1] / ext[0] - 2.0).abs() < 1e-5 && (ext[2] / ext[0] - 4.0).abs() < 1e-5);
        for k in 0..3 {
            assert!(((lo[k] + hi[k]) / 2.0 - 0.5).abs() < 1e-6);
        }
        // the nose (source x = -3) maps to the largest z
        let nose = t.apply([-3.0, 0.0, 1.0]);
        assert!((nose[2] - hi[2]).abs() < 1e-6);
        assert!(AxisRule { up: SignedAxis::PosY, forward: SignedAxis::NegY }.validate().is_err());
    }
}

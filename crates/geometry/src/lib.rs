//! motionkit-geometry: planar and 3D geometry shared by every method.
//!
//! Owns: SE(2) poses and heading-aligned local frames ([`se2`]), polygons (area, point-in-polygon,
//! convex clipping), oriented boxes (corners, overlap area, IoU, disk approximations) ([`shapes`]),
//! occupancy rasters with a world<->pixel transform ([`raster`]), and 3D rotations (matrices,
//! axis-angle, quaternions, Euler angles) for the body models ([`rot3`]), depth images of
//! triangle meshes by a software z-buffer ([`depth`]), farthest-point sampling
//! ([`sampling`]), nearest neighbours ([`kdtree`]) and similarity alignment of
//! corresponding point sets with RANSAC ([`align`]).
//!
//! May depend on: serde only. Pure `f64` host code, no tensors: the method crates turn these
//! into tensors where they need gradients.

pub mod align;
pub mod depth;
pub mod kdtree;
pub mod raster;
pub mod rot3;
pub mod sampling;
pub mod se2;
pub mod shapes;

pub use raster::{Grid, Raster};
pub use se2::{Se2, wrap_angle};
pub use shapes::{OrientedBox, Polygon};

/// A 2D point or vector.
pub type P2 = [f64; 2];

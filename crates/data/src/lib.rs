//! motionkit-data: dataset formats, loaders and generators.
//!
//! Owns: the 2D multi-agent [`scene::Scene`] (tracks at a fixed rate, obstacle polygons, an
//! optional occupancy map) and its on-disk format ([`scene`]), the ORCA crowd generator used
//! for ORCA-Maps / ORCA-Interact ([`orca`]), and a reader for the ETH/UCY text format
//! ([`ethucy`]); for vehicles, road networks with their lane graph and map rasters ([`roadnet`]),
//! traffic scenes ([`traffic`]) and the SUMO pipeline that makes them ([`sumo`]); for bodies
//! and objects, file formats users hold: BVH motion capture ([`bvh`]), NumPy archives
//! ([`npz`]) and meshes/point clouds ([`mesh`]).
//!
//! May depend on: motionkit-base (error, seeded rng, atomic writes, progress), motionkit-geometry,
//! serde, image (map PNGs), rayon, dodgy_2d (ORCA), roxmltree (SUMO XML), miniz_oxide and
//! crc32fast (NPZ). Never on a method crate.

pub mod bvh;
pub mod ethucy;
pub mod mesh;
pub mod npz;
pub mod objects;
pub mod obstacles;
pub mod orca;
pub mod roadnet;
pub mod scene;
pub mod sumo;
pub mod traffic;
pub mod zip;

pub use scene::{Dataset, MapLayer, Scene, Track};

pub use motionkit_base::{Error, Result};

/// Bad input in the file (or field, or option) `path`.
pub(crate) fn invalid(path: impl AsRef<std::path::Path>, msg: impl std::fmt::Display) -> Error {
    Error::invalid(path.as_ref().display(), msg)
}

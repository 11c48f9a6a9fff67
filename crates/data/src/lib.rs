//! motionkit-data: dataset formats, loaders and generators.
//!
//! Owns: the 2D multi-agent [`scene::Scene`] (tracks at a fixed rate, obstacle polygons, an
//! optional occupancy map) and its on-disk format ([`scene`]), the ORCA crowd generator used
//! for ORCA-Maps / ORCA-Interact ([`orca`]), and a reader for the ETH/UCY text format
//! ([`ethucy`]); for vehicles, road networks with their lane graph and map rasters ([`roadnet`]),
//! traffic scenes ([`traffic`]) and the SUMO pipeline that makes them ([`sumo`]).
//!
//! May depend on: motionkit-core (seeded rng, atomic writes), motionkit-geometry, serde,
//! image (map PNGs), rayon, dodgy_2d (ORCA), roxmltree (SUMO XML). Never on a method crate.

pub mod ethucy;
pub mod orca;
pub mod roadnet;
pub mod scene;
pub mod sumo;
pub mod traffic;

pub use scene::{Dataset, MapLayer, Scene, Track};

/// Errors of the data crate; each names the file and field involved.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: {msg}")]
    Invalid { path: String, msg: String },
    #[error(transparent)]
    Core(#[from] motionkit_core::CoreError),
}

pub type Result<T, E = DataError> = std::result::Result<T, E>;

pub(crate) fn invalid(path: impl AsRef<std::path::Path>, msg: impl Into<String>) -> DataError {
    DataError::Invalid { path: path.as_ref().display().to_string(), msg: msg.into() }
}

//! motionkit-viz: pictures of 2D scenes and of 3D meshes.
//!
//! Owns: an RGBA [`Canvas`] with a world->image view (map rasters, polygons, trajectories with
//! alpha, circles, oriented boxes, 8x8 bitmap text), PNG output, animated GIF output of a series
//! of canvases ([`save_gif`]), line charts ([`chart`]), small HTML report helpers ([`html`]),
//! traffic scenes on their road maps ([`traffic`]) and a z-buffered software renderer of meshes
//! on a checkered floor ([`mesh3d`]).
//!
//! May depend on: motionkit-geometry (shapes, rasters), motionkit-data (traffic scenes and road
//! rasters, for [`traffic`]), motionkit-base (error, atomic file writes only), image (PNG), gif,
//! font8x8. Never on a method crate: methods call viz, not the reverse.

pub mod canvas;
pub mod chart;
pub mod html;
pub mod mesh3d;
pub mod traffic;

pub use canvas::{Canvas, Rgb, View, palette, save_gif};

//! The physics engine, behind one module: MuJoCo's C library loaded at run time
//! ([`mujoco`]), the generated struct offsets of the pinned version ([`layout`]) and where the
//! library is found or fetched ([`setup`]). Nothing outside this module touches MuJoCo.

mod layout;
pub mod mujoco;
pub mod setup;

pub use mujoco::{Contact, Data, Model, MuJoCo, PINNED_VERSION};
pub use setup::{locate, locate_or_setup};

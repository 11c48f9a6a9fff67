//! motionkit-strive: STRIVE (thesis chapter 4), adversarial generation of accident-prone traffic
//! scenarios against a black-box planner.
//!
//! Owns: the scene-level graph CVAE traffic model decoding through a kinematic bicycle model
//! ([`model`], [`bicycle`]), its differentiable collision penalties ([`collision`]), training
//! ([`train`]), planners and the external planner protocol ([`planner`]), adversarial and
//! solution optimization ([`attack`]), the Bicycle baseline ([`baseline`]), collision
//! clustering ([`cluster`]), metrics, planner tuning ([`tune`]), pictures and the thesis
//! tables ([`report`]).
//!
//! May depend on: motionkit-core (tensors, blocks, optimizers, checkpoints), -geometry, -data
//! (traffic scenes, road networks, SUMO), -eval, -viz. Never on another method crate.
pub mod render;

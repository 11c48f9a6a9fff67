//! Progress reporting: long-running library work reports through [`Progress`]; the CLI draws it
//! as a progress bar. Defined in motionkit-base so that crates without tensors share it.

pub use motionkit_base::progress::*;

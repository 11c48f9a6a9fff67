//! The reconstruction baselines of thesis Table 3.2: CaSPR-Atlas (CaSPR's encoder and latent
//! ODE with a 64-patch AtlasNet decoder trained with Chamfer) and a PointFlow-style per-frame
//! canonical autoencoder whose latents are interpolated linearly in time.

pub mod atlas;
pub mod pointflow;

//! What the integration tests share: a small world of one walking clip.

use std::path::Path;
use std::sync::Arc;

use motionkit_pacer::env::{EnvConfig, World, WorldSources};
use motionkit_pacer::sim;

/// The humanoid of `betas` with the `0walk_forward` clips (plain and mirrored) as reference.
pub fn walking_world(betas: &[f64], config: EnvConfig) -> Arc<World> {
    let mj = sim::locate_or_setup().expect("MuJoCo library");
    let sources = WorldSources {
        body: motionkit_body::model::default_dir(),
        motion: vec![motionkit_base::assets::resolve(Path::new("data/humor-deepmimic"))],
        clip_filter: vec!["0walk_forward".into()],
        betas: betas.to_vec(),
    };
    Arc::new(World::build(&mj, &sources, config).unwrap())
}

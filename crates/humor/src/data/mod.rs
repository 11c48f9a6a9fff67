//! HuMoR's motion data: importers (DeepMimic clips from the pybullet wheel; BVH and
//! AMASS-style NPZ come next), processed clips ([`clip`]), and the dataset directory with its
//! split by clip.
//!
//! Layout of a dataset directory: `clips/NAME.npz` (one processed clip each), `dataset.json`
//! (sources, split, durations). Mirrored clips (`NAME_mirror`) share their clip's split.

pub mod clip;
pub mod deepmimic;

use std::path::{Path, PathBuf};

use motionkit_body::{BodyModel, BodyTensors};
use motionkit_core::backend::Device;
use serde::{Deserialize, Serialize};

pub use clip::Clip;

use crate::{Error, Result};

/// Which part of the data a clip belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Val,
    Test,
}

/// One clip of a dataset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClipEntry {
    pub name: String,
    pub split: Split,
    pub frames: usize,
    pub mirrored: bool,
    pub source: String,
}

/// `dataset.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DatasetIndex {
    pub fps: f64,
    pub description: String,
    pub clips: Vec<ClipEntry>,
}

impl DatasetIndex {
    pub fn seconds(&self, split: Option<Split>) -> f64 {
        self.clips
            .iter()
            .filter(|c| split.is_none_or(|s| c.split == s))
            .map(|c| c.frames as f64 / self.fps)
            .sum()
    }

    pub fn read(dir: &Path) -> Result<DatasetIndex> {
        let path = dir.join("dataset.json");
        serde_json::from_str(&motionkit_base::fs::read_text(&path)?)
            .map_err(|e| Error::invalid(path.display(), format!("not a HuMoR dataset index: {e}")))
    }

    /// Load the clips of one split.
    pub fn load(&self, dir: &Path, split: Split) -> Result<Vec<Clip>> {
        self.clips
            .iter()
            .filter(|c| c.split == split)
            .map(|c| Clip::read(&clip_path(dir, &c.name)))
            .collect()
    }
}

pub fn clip_path(dir: &Path, name: &str) -> PathBuf {
    dir.join("clips").join(format!("{name}.npz"))
}

/// The split of the DeepMimic clips: test clips are never seen in training.
pub fn deepmimic_split(name: &str) -> Split {
    match name {
        "dance_b" | "getup_faceup" | "turn_right1" | "kick" => Split::Test,
        "punch" | "turn_left1" => Split::Val,
        _ => Split::Train,
    }
}

/// Options of the DeepMimic import.
#[derive(Clone, Debug)]
pub struct DeepMimicImport {
    /// Looping clips are repeated to at least this many seconds (0 = never).
    pub loop_seconds: f64,
    pub mirror: bool,
}

/// Import every DeepMimic clip under `from` (`humanoid3d_*.txt` and `walker/*.txt`) into a
/// dataset directory `out`.
pub fn import_deepmimic(
    from: &Path,
    out: &Path,
    opts: &DeepMimicImport,
    model: &BodyModel,
    device: &Device,
) -> Result<DatasetIndex> {
    let mut files: Vec<PathBuf> = Vec::new();
    for dir in [from.to_path_buf(), from.join("walker")] {
        let Ok(entries) = std::fs::read_dir(&dir) else { continue };
        for e in entries.flatten() {
            let p = e.path();
            if p.extension().is_some_and(|x| x == "txt") {
                files.push(p);
            }
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(Error::invalid(
            from.display(),
            "no DeepMimic clips (*.txt) here or in walker/",
        ));
    }
    let body = BodyTensors::new(model, device);
    let betas = deepmimic::fit_betas(model);
    let mut clips = Vec::new();
    for path in &files {
        let dm =
            deepmimic::DeepMimicClip::read(path)?.looped(opts.loop_seconds).resampled(clip::FPS);
        let source = format!(
            "DeepMimic {} (pybullet 3.2.7 pybullet_data){}",
            path.file_name().unwrap().to_string_lossy(),
            if dm.looping && opts.loop_seconds > 0.0 { ", looped" } else { "" }
        );
        let motion = deepmimic::retarget(&dm, model, &betas, clip::FPS);
        let mut variants = vec![(dm.name.clone(), motion.clone(), false)];
        if opts.mirror {
            variants.push((
                format!("{}_mirror", dm.name),
                clip::mirror_motion(model, &motion),
                true,
            ));
        }
        for (name, m, mirrored) in variants {
            let c = Clip::from_motion(&name, &source, &m, model, &body, device)?;
            c.write(&clip_path(out, &name))?;
            clips.push(ClipEntry {
                name,
                split: deepmimic_split(&dm.name),
                frames: c.frames(),
                mirrored,
                source: source.clone(),
            });
        }
    }
    let index = DatasetIndex {
        fps: clip::FPS,
        description: "DeepMimic clips of the pybullet wheel retargeted onto the anny cmu_mb body (about 40 s of motion before looping and mirroring; AMASS has about 40 h)".to_string(),
        clips,
    };
    let json = serde_json::to_string_pretty(&index).expect("index serializes");
    motionkit_base::fs::write_atomic(&out.join("dataset.json"), json.as_bytes())?;
    Ok(index)
}

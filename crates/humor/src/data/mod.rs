//! HuMoR's motion data: importers (DeepMimic clips from the pybullet wheel, BVH, AMASS-style
//! NPZ), all retargeted onto the cmu_mb rig ([`retarget`]); processed clips ([`clip`]); and
//! the dataset directory with its split by clip.
//!
//! Layout of a dataset directory: `clips/NAME.npz` (one processed clip each), `dataset.json`
//! (sources, split, durations). Mirrored clips (`NAME_mirror`) share their clip's split.
//! Importing into a directory that holds a dataset adds to it: a clip of the same name is
//! replaced only when it came from the same source.
//!
//! Heading is not augmented: every transition is modelled in the canonical frame of its
//! previous state (see [`crate::state`]), which removes the heading exactly, so turning a
//! clip about the vertical changes no training input (a test checks this).

pub mod amass;
pub mod bvh;
pub use motionkit_body::clip;
pub mod deepmimic;
pub mod retarget;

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

/// Which split imported clips go to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SplitChoice {
    /// From a hash of the clip's name: 10 % test, 10 % val, the rest train (stable, so the
    /// same file always lands in the same split).
    ByName,
    Fixed(Split),
}

impl SplitChoice {
    pub fn of(self, name: &str) -> Split {
        match self {
            SplitChoice::Fixed(s) => s,
            SplitChoice::ByName => {
                let h = name
                    .bytes()
                    .fold(0xcbf29ce484222325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100000001b3));
                match h % 10 {
                    0 => Split::Test,
                    1 => Split::Val,
                    _ => Split::Train,
                }
            }
        }
    }
}

/// A retargeted motion on its way into a dataset.
#[derive(Clone, Debug)]
pub struct ImportedMotion {
    pub name: String,
    pub source: String,
    pub split: Split,
    /// At any frame rate (resampled to 30 fps on import).
    pub motion: motionkit_body::io::Motion,
}

/// Process motions into clips and add them to the dataset in `out` (created if absent).
/// Every clip is built and checked before anything is written; the index is written last.
pub fn add_to_dataset(
    out: &Path,
    motions: &[ImportedMotion],
    mirror: bool,
    description: &str,
    model: &BodyModel,
    device: &Device,
) -> Result<DatasetIndex> {
    let mut index = if out.join("dataset.json").exists() {
        DatasetIndex::read(out)?
    } else {
        DatasetIndex { fps: clip::FPS, description: description.to_string(), clips: vec![] }
    };
    if !index.description.contains(description) {
        index.description = format!("{}; {description}", index.description);
    }
    let body = BodyTensors::new(model, device);
    let mut built = Vec::new();
    for m in motions {
        let motion = retarget::resample(&m.motion, clip::FPS);
        if motion.frames() < 2 {
            return Err(Error::invalid(
                &m.source,
                format!("{} frames at 30 fps, expected at least 2", motion.frames()),
            ));
        }
        let mut variants = vec![(m.name.clone(), motion.clone(), false)];
        if mirror {
            variants.push((
                format!("{}_mirror", m.name),
                clip::mirror_motion(model, &motion),
                true,
            ));
        }
        for (name, motion, mirrored) in variants {
            let c = Clip::from_motion(&name, &m.source, &motion, model, &body, device)?;
            if let Some(old) = index.clips.iter().find(|e| e.name == name && e.source != m.source) {
                return Err(Error::invalid(
                    out.join("dataset.json").display(),
                    format!(
                        "a clip named '{name}' is already there from {} (rename the new file or import into another directory)",
                        old.source
                    ),
                ));
            }
            let entry = ClipEntry {
                name,
                split: m.split,
                frames: c.frames(),
                mirrored,
                source: m.source.clone(),
            };
            built.push((c, entry));
        }
    }
    let mut names = std::collections::BTreeSet::new();
    if let Some((c, _)) = built.iter().find(|(c, _)| !names.insert(c.name.clone())) {
        return Err(Error::invalid(
            &c.source,
            format!("two imported clips are named '{}' (file names must differ)", c.name),
        ));
    }
    for (c, entry) in built {
        c.write(&clip_path(out, &entry.name))?;
        index.clips.retain(|e| e.name != entry.name);
        index.clips.push(entry);
    }
    let json = serde_json::to_string_pretty(&index).expect("index serializes");
    motionkit_base::fs::write_atomic(&out.join("dataset.json"), json.as_bytes())?;
    Ok(index)
}

/// The clip name of an imported file: its stem.
pub fn clip_name(path: &Path) -> String {
    path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()
}

/// Import files into the dataset in `out`, each read into a motion by `read`; `kind` names
/// the format in each clip's source.
#[allow(clippy::too_many_arguments)]
fn import_files(
    files: &[PathBuf],
    out: &Path,
    kind: &str,
    description: &str,
    read: impl Fn(&Path) -> Result<motionkit_body::io::Motion>,
    split: SplitChoice,
    mirror: bool,
    model: &BodyModel,
    device: &Device,
) -> Result<DatasetIndex> {
    let motions = files
        .iter()
        .map(|f| {
            let name = clip_name(f);
            Ok(ImportedMotion {
                split: split.of(&name),
                source: format!("{kind} {}", f.display()),
                motion: read(f)?,
                name,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    add_to_dataset(out, &motions, mirror, description, model, device)
}

/// Import BVH files into the dataset in `out`.
pub fn import_bvh_files(
    files: &[PathBuf],
    out: &Path,
    opts: &bvh::BvhImport,
    split: SplitChoice,
    mirror: bool,
    model: &BodyModel,
    device: &Device,
) -> Result<DatasetIndex> {
    let description = "BVH files retargeted onto the anny cmu_mb body";
    let read = |f: &Path| bvh::import(f, model, opts);
    import_files(files, out, "BVH", description, read, split, mirror, model, device)
}

/// Import AMASS-style NPZ files into the dataset in `out`.
pub fn import_amass_files(
    files: &[PathBuf],
    out: &Path,
    opts: &amass::AmassImport,
    split: SplitChoice,
    mirror: bool,
    model: &BodyModel,
    device: &Device,
) -> Result<DatasetIndex> {
    let description = "AMASS-style SMPL-22 motion retargeted onto the anny cmu_mb body";
    let read = |f: &Path| amass::import(f, model, opts);
    import_files(files, out, "AMASS-style NPZ", description, read, split, mirror, model, device)
}

/// Options of the DeepMimic import.
#[derive(Clone, Debug)]
pub struct DeepMimicImport {
    /// Looping clips are repeated to at least this many seconds (0 = never).
    pub loop_seconds: f64,
    pub mirror: bool,
}

/// Import every DeepMimic clip under `from` (`humanoid3d_*.txt` and `walker/*.txt`) into the
/// dataset in `out`.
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
    let betas = deepmimic::fit_betas(model);
    let motions = files
        .iter()
        .map(|path| {
            let dm = deepmimic::DeepMimicClip::read(path)?
                .looped(opts.loop_seconds)
                .resampled(clip::FPS);
            let source = format!(
                "DeepMimic {} (pybullet 3.2.7 pybullet_data){}",
                path.file_name().unwrap().to_string_lossy(),
                if dm.looping && opts.loop_seconds > 0.0 { ", looped" } else { "" }
            );
            Ok(ImportedMotion {
                split: deepmimic_split(&dm.name),
                motion: deepmimic::retarget(&dm, model, &betas, clip::FPS),
                name: dm.name,
                source,
            })
        })
        .collect::<Result<Vec<_>>>()?;
    add_to_dataset(
        out,
        &motions,
        opts.mirror,
        "DeepMimic clips of the pybullet wheel retargeted onto the anny cmu_mb body (about 40 s of motion before looping and mirroring; AMASS has about 40 h)",
        model,
        device,
    )
}

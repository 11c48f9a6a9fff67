//! BVH motion capture (CMU as converted by cgspeed, Mixamo, most DCC exports) onto the cmu_mb
//! rig.
//!
//! Joints are matched to cmu_mb bones by name: the rig's own names (which are CMU's), then
//! common aliases (Mixamo's spine, `LeftThigh`, `LeftKnee`, `LeftCollar`, ...), compared
//! without case and without a namespace prefix such as `mixamorig:`; a joint map overrides
//! any of them. The body axes come from the rest skeleton: up is the axis the user names (Y
//! for nearly every BVH), left the direction from the right hip to the left. Bones the file
//! lacks copy their parent's rotation; the legs and arms must be there.

use std::collections::BTreeMap;
use std::path::Path;

use motionkit_body::BodyModel;
use motionkit_body::io::Motion;
use motionkit_data::bvh::Bvh;
use motionkit_geometry::rot3::{self, V3};

use super::retarget::{self, Aim, BoneSource, LimbTargets, Retargeting, SourceFrame};
use crate::{Error, Result};

/// The source's up axis.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum UpAxis {
    #[default]
    Y,
    Z,
}

impl UpAxis {
    pub fn vector(self) -> V3 {
        match self {
            UpAxis::Y => [0.0, 1.0, 0.0],
            UpAxis::Z => [0.0, 0.0, 1.0],
        }
    }
}

/// Options of the BVH import.
#[derive(Clone, Debug, Default)]
pub struct BvhImport {
    pub up: UpAxis,
    /// cmu_mb bone -> BVH joint name, overriding the name matching.
    pub joint_map: BTreeMap<String, String>,
    /// Metres per BVH unit. Given, the body's shape is fitted to the file's limb lengths and
    /// the root moves in metres; not given, the mean body is used and the root is scaled by
    /// the ratio of leg lengths.
    pub metres_per_unit: Option<f64>,
}

/// Bones a BVH must provide (directly, by alias or through the joint map).
pub const REQUIRED: [&str; 11] = [
    "Hips",
    "LeftUpLeg",
    "LeftLeg",
    "LeftFoot",
    "RightUpLeg",
    "RightLeg",
    "RightFoot",
    "LeftArm",
    "LeftForeArm",
    "RightArm",
    "RightForeArm",
];

/// Other names of a left-side or central cmu_mb bone (right-side names are derived).
fn aliases(bone: &str, mixamo_spine: bool) -> &'static [&'static str] {
    match (bone, mixamo_spine) {
        ("LowerBack", true) => &["Spine"],
        ("Spine", true) => &["Spine1"],
        ("Spine1", true) => &["Spine2"],
        ("Hips", _) => &["Hip", "Pelvis", "Root"],
        ("LowerBack", false) => &["Abdomen", "Waist"],
        ("Spine1", false) => &["Chest", "Spine2"],
        ("LeftUpLeg", _) => &["LeftThigh", "LeftHip", "LThigh", "LHip", "LeftUpperLeg"],
        ("LeftLeg", _) => &["LeftKnee", "LeftShin", "LShin", "LKnee", "LeftLowerLeg"],
        ("LeftFoot", _) => &["LeftAnkle", "LFoot", "LAnkle"],
        ("LeftToeBase", _) => &["LeftToe", "LeftToes", "LToe", "LeftToe_End"],
        ("LeftShoulder", _) => &["LeftCollar", "LCollar", "LeftClavicle", "LClavicle"],
        ("LeftArm", _) => &["LeftUpArm", "LeftUpperArm", "LShldr", "LUpArm"],
        ("LeftForeArm", _) => &["LeftLowArm", "LeftLowerArm", "LeftElbow", "LForeArm"],
        ("LeftHand", _) => &["LeftWrist", "LHand"],
        ("LeftHandFinger1", _) => &["LeftHandIndex1"],
        _ => &[],
    }
}

fn mirror_name(name: &str) -> String {
    if let Some(rest) = name.strip_prefix("Left") {
        format!("Right{rest}")
    } else if let Some(rest) = name.strip_prefix('L').filter(|r| r.starts_with(char::is_uppercase))
    {
        format!("R{rest}")
    } else {
        name.to_string()
    }
}

/// Names to try for a cmu_mb bone, its own first.
fn candidates(bone: &str, mixamo_spine: bool) -> Vec<String> {
    let (base, flip) = match bone.strip_prefix("Right") {
        Some(rest) => (format!("Left{rest}"), true),
        None if bone == "RHipJoint" => ("LHipJoint".to_string(), true),
        None if bone == "RThumb" => ("LThumb".to_string(), true),
        None => (bone.to_string(), false),
    };
    let mut names = vec![bone.to_string()];
    for a in aliases(&base, mixamo_spine) {
        names.push(if flip { mirror_name(a) } else { a.to_string() });
    }
    names
}

/// A BVH joint name without namespace or `mixamorig` prefix, lower case.
fn normalized(name: &str) -> String {
    let tail = name.rsplit(':').next().unwrap_or(name);
    let tail = tail.strip_prefix("mixamorig").map(|t| t.trim_start_matches('_')).unwrap_or(tail);
    tail.to_ascii_lowercase()
}

/// Rest position of every joint (all channels zero).
fn rest_positions(bvh: &Bvh) -> Vec<V3> {
    let mut out: Vec<V3> = Vec::with_capacity(bvh.joints.len());
    for j in &bvh.joints {
        out.push(match j.parent {
            None => [0.0; 3],
            Some(p) => rot3::add(out[p], j.offset),
        });
    }
    out
}

/// Which BVH joint drives each cmu_mb bone (None: copies its parent).
pub fn match_joints(
    bvh: &Bvh,
    path: &str,
    model: &BodyModel,
    joint_map: &BTreeMap<String, String>,
) -> Result<Vec<Option<usize>>> {
    let by_name: BTreeMap<String, usize> =
        bvh.joints.iter().enumerate().map(|(i, j)| (normalized(&j.name), i)).collect();
    let mixamo_spine = by_name.contains_key("spine2") && !by_name.contains_key("lowerback");
    for (bone, joint) in joint_map {
        if model.bone(bone).is_none() {
            return Err(Error::invalid(
                "joint map",
                format!(
                    "'{bone}' is not a cmu_mb bone (expected one of {})",
                    model.meta.bone_names.join(", ")
                ),
            ));
        }
        if !by_name.contains_key(&normalized(joint)) {
            return Err(Error::invalid(
                path,
                format!("joint map names BVH joint '{joint}' for '{bone}', which the file lacks"),
            ));
        }
    }
    let mut matched: Vec<Option<usize>> = model
        .meta
        .bone_names
        .iter()
        .map(|bone| match joint_map.get(bone) {
            Some(j) => by_name.get(&normalized(j)).copied(),
            None => candidates(bone, mixamo_spine)
                .iter()
                .find_map(|n| by_name.get(&n.to_ascii_lowercase()).copied()),
        })
        .collect();
    // one joint drives one bone: the first bone (in rig order) that matched it keeps it
    for c in 0..matched.len() {
        if let Some(j) = matched[c] {
            for later in matched.iter_mut().skip(c + 1) {
                if *later == Some(j) {
                    *later = None;
                }
            }
        }
    }
    let missing: Vec<&str> =
        REQUIRED.iter().copied().filter(|b| matched[model.bone(b).unwrap()].is_none()).collect();
    if !missing.is_empty() {
        let names: Vec<&str> = bvh.joints.iter().map(|j| j.name.as_str()).collect();
        return Err(Error::invalid(
            path,
            format!(
                "unknown joint names: no joint for cmu_mb bone(s) {} (the file has {}); map them with a joint map (--joint-map FILE, lines like LeftUpLeg = \"l_thigh\")",
                missing.join(", "),
                names.join(", ")
            ),
        ));
    }
    Ok(matched)
}

/// The bones each bone is aimed at, in order of preference (the first one matched wins).
fn aim_targets(bone: &str) -> Vec<String> {
    let (side, base) = if let Some(rest) = bone.strip_prefix("Right") {
        ("Right", format!("Left{rest}"))
    } else if bone == "RHipJoint" {
        ("Right", "LHipJoint".to_string())
    } else {
        ("Left", bone.to_string())
    };
    let targets: &[&str] = match base.as_str() {
        "LHipJoint" => &["LeftUpLeg"],
        "LeftUpLeg" => &["LeftLeg"],
        "LeftLeg" => &["LeftFoot"],
        "LeftFoot" => &["LeftToeBase"],
        "LowerBack" => &["Spine", "Spine1", "Neck"],
        "Spine" => &["Spine1", "Neck"],
        "Spine1" => &["Neck", "Neck1", "Head"],
        "Neck" => &["Neck1", "Head"],
        "Neck1" => &["Head"],
        "LeftShoulder" => &["LeftArm"],
        "LeftArm" => &["LeftForeArm"],
        "LeftForeArm" => &["LeftHand"],
        "LeftHand" => &["LeftFingerBase", "LeftHandFinger1"],
        "LeftFingerBase" => &["LeftHandFinger1"],
        _ => &[],
    };
    targets
        .iter()
        .map(|t| if side == "Right" { t.replacen("Left", "Right", 1) } else { t.to_string() })
        .collect()
}

/// The rest direction from joint `j` towards its descendant `target`: to the first joint on
/// the way that is away from `j` (None when `target` does not descend from `j`).
fn direction_towards(bvh: &Bvh, rest: &[V3], j: usize, target: usize) -> Option<V3> {
    let mut path = vec![target];
    while let Some(p) = bvh.joints[*path.last().unwrap()].parent {
        if p == j {
            break;
        }
        path.push(p);
    }
    if bvh.joints[*path.last().unwrap()].parent != Some(j) {
        return None;
    }
    let length = rot3::norm(rot3::sub(rest[target], rest[j]));
    path.iter().rev().map(|&k| rot3::sub(rest[k], rest[j])).find(|d| rot3::norm(*d) > 1e-3 * length)
}

/// Read a BVH file and retarget it onto the body model (at the file's frame rate).
pub fn import(path: &Path, model: &BodyModel, opts: &BvhImport) -> Result<Motion> {
    let at = path.display().to_string();
    let bvh = Bvh::read(path)?;
    if let Some(m) = opts.metres_per_unit.filter(|m| !(*m > 0.0 && m.is_finite())) {
        return Err(Error::invalid(&at, format!("metres per unit {m}, expected > 0")));
    }
    let matched = match_joints(&bvh, &at, model, &opts.joint_map)?;
    let rest = rest_positions(&bvh);
    let joint = |bone: &str| matched[model.bone(bone).unwrap()].unwrap();
    let left = rot3::sub(rest[joint("LeftUpLeg")], rest[joint("RightUpLeg")]);
    let axes = retarget::body_axes_from(opts.up.vector(), left).ok_or_else(|| {
        Error::invalid(&at, "the hips lie along the up axis at rest (is --up right?)")
    })?;
    let names = &model.meta.bone_names;
    let bones: Vec<BoneSource> = (0..names.len())
        .map(|c| match matched[c] {
            None => BoneSource::Parent,
            Some(j) => {
                let aim = aim_targets(&names[c]).iter().find_map(|t| {
                    let child = model.bone(t)?;
                    let d = direction_towards(&bvh, &rest, j, matched[child]?)?;
                    Some(Aim { anny_child: child, source_direction: d })
                });
                BoneSource::Joint { joint: j, aim }
            }
        })
        .collect();
    let length = |a: &str, b: &str| rot3::norm(rot3::sub(rest[joint(b)], rest[joint(a)]));
    let (betas, root_scale) = match opts.metres_per_unit {
        Some(m) => {
            let pairs = [
                ("LeftUpLeg", "LeftLeg"),
                ("LeftLeg", "LeftFoot"),
                ("RightUpLeg", "RightLeg"),
                ("RightLeg", "RightFoot"),
                ("LeftArm", "LeftForeArm"),
                ("RightArm", "RightForeArm"),
            ];
            let targets = LimbTargets {
                limbs: pairs
                    .iter()
                    .map(|&(a, b)| {
                        (model.bone(a).unwrap(), model.bone(b).unwrap(), m * length(a, b))
                    })
                    .collect(),
                shoulder_height: None,
            };
            (retarget::fit_betas(model, &targets), m)
        }
        None => {
            let betas = vec![0.0; model.beta_count()];
            let heads = model.rest_heads(&betas);
            let anny_leg = |a: &str, b: &str| {
                rot3::norm(rot3::sub(heads[model.bone(b).unwrap()], heads[model.bone(a).unwrap()]))
            };
            let leg = |f: &dyn Fn(&str, &str) -> f64| {
                f("LeftUpLeg", "LeftLeg")
                    + f("LeftLeg", "LeftFoot")
                    + f("RightUpLeg", "RightLeg")
                    + f("RightLeg", "RightFoot")
            };
            let source_leg = leg(&length);
            if source_leg.is_nan() || source_leg <= 0.0 {
                return Err(Error::invalid(&at, "the legs have zero length at rest"));
            }
            (betas, leg(&anny_leg) / source_leg)
        }
    };
    let mapping =
        Retargeting { world_axes: axes, body_axes: axes, bones, root_scale, root_offset: [0.0; 3] };
    let frames: Vec<SourceFrame> = (0..bvh.frames.len())
        .map(|f| {
            let g = bvh.global(f);
            SourceFrame { root: g[0].1, global: g.iter().map(|x| x.0).collect() }
        })
        .collect();
    Ok(mapping.apply(&frames, model, &betas, frame_rate(bvh.frame_time)))
}

/// Frames per second of a BVH frame time, snapped to a whole rate within 0.1 % (files write
/// `0.033333` for 30 fps).
pub fn frame_rate(frame_time: f64) -> f64 {
    let fps = 1.0 / frame_time;
    if (fps - fps.round()).abs() < 1e-3 * fps { fps.round() } else { fps }
}

/// A joint map file: TOML lines `BoneName = "bvh joint"`.
pub fn read_joint_map(path: &Path) -> Result<BTreeMap<String, String>> {
    let text = motionkit_base::fs::read_text(path)?;
    toml::from_str(&text).map_err(|e| {
        Error::invalid(
            path.display(),
            format!("not a joint map (TOML lines like LeftUpLeg = \"l_thigh\"): {e}"),
        )
    })
}

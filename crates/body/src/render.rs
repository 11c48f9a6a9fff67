//! Pictures of motion: the skinned body on a checkered floor, contacts in colour, observed
//! points and a path on the floor drawn over it (HuMoR's fits and samples, PACER's simulations).

use std::path::Path;

use motionkit_core::backend::Device;
use motionkit_geometry::rot3::V3;
use motionkit_viz::mesh3d::{Camera, Scene3d};
use motionkit_viz::{Canvas, Rgb, save_gif};

use crate::io::{Motion, posed_vertices};
use crate::{BodyModel, BodyTensors, Result};

/// Bones whose vertices light up for each of the 9 contacts.
const CONTACT_BONES: [&[&str]; 9] = [
    &["Hips"],
    &["LeftLeg"],
    &["RightLeg"],
    &["LeftFoot"],
    &["RightFoot"],
    &["LeftToeBase"],
    &["RightToeBase"],
    &["LeftHand", "LThumb", "LeftFingerBase", "LeftHandFinger1"],
    &["RightHand", "RThumb", "RightFingerBase", "RightHandFinger1"],
];

const SKIN: Rgb = Rgb(120, 150, 205);
const CONTACT: Rgb = Rgb(225, 70, 60);

/// What to draw besides the body.
#[derive(Clone, Copy, Debug, Default)]
pub struct Overlay<'a> {
    /// Per frame probabilities of the 9 contacts, drawn above 0.5.
    pub contacts: Option<&'a [[f64; 9]]>,
    /// Per frame observed points, drawn as dots over the body.
    pub points: Option<&'a [Vec<V3>]>,
    /// A path on the floor (x, y), drawn as a line of dots under the body.
    pub path: Option<&'a [[f64; 2]]>,
}

/// Render every frame of `motion`.
pub fn render_frames(
    model: &BodyModel,
    body: &BodyTensors,
    motion: &Motion,
    overlay: Overlay,
    size: usize,
    device: &Device,
) -> Result<Vec<Canvas>> {
    let contacts = overlay.contacts;
    let frames = posed_vertices(model, body, motion, device)?;
    let dominant: Vec<usize> = (0..model.vertex_count())
        .map(|v| {
            let k = model.influences;
            let row = &model.skin_weights[v * k..(v + 1) * k];
            let best = (0..k).max_by(|&a, &b| row[a].total_cmp(&row[b])).unwrap_or(0);
            model.skin_bones[v * k + best] as usize
        })
        .collect();
    let contact_of_bone: Vec<Option<usize>> = (0..model.bone_count())
        .map(|b| {
            CONTACT_BONES.iter().position(|names| names.iter().any(|n| model.bone(n) == Some(b)))
        })
        .collect();
    let xs: Vec<f64> = motion.translation.iter().map(|p| p[0]).collect();
    let ys: Vec<f64> = motion.translation.iter().map(|p| p[1]).collect();
    let ((x0, x1), (y0, y1)) = (min_max(&xs), min_max(&ys));
    let target = [(x0 + x1) / 2.0, (y0 + y1) / 2.0, 0.8];
    let extent = (x1 - x0).max(y1 - y0);
    // Motion that stays within about 3 m is framed whole; a longer walk is followed, the camera
    // keeping its distance and direction while its target moves with the root.
    let follows = extent > TRACKING_EXTENT;
    let fixed =
        Camera::orbit(target, 2.8 + 0.9 * extent.min(TRACKING_EXTENT), 0.6, 0.22, size, size);
    let mut out = Vec::with_capacity(frames.len());
    for (t, v) in frames.iter().enumerate() {
        let camera = if follows {
            let [x, y, _] = motion.translation[t];
            Camera::orbit([x, y, 0.8], 2.8 + 0.9 * TRACKING_EXTENT, 0.6, 0.22, size, size)
        } else {
            fixed.clone()
        };
        let mut scene = Scene3d::new(camera.clone(), Rgb(245, 245, 242));
        scene.floor([x0 - 1.5, y0 - 1.5], [x1 + 1.5, y1 + 1.5], 0.5);
        let on: [bool; 9] = contacts
            .and_then(|c| c.get(t))
            .map(|c| std::array::from_fn(|k| c[k] > 0.5))
            .unwrap_or([false; 9]);
        let colors: Vec<Rgb> = dominant
            .iter()
            .map(|&b| if contact_of_bone[b].is_some_and(|k| on[k]) { CONTACT } else { SKIN })
            .collect();
        for p in overlay.path.into_iter().flatten() {
            if let Some([x, y, _]) = camera.project([p[0], p[1], 0.0]) {
                dot(&mut scene.canvas, x, y, PATH);
            }
        }
        scene.mesh(v, &model.faces, &colors);
        for p in overlay.points.and_then(|p| p.get(t)).into_iter().flatten() {
            if let Some([x, y, _]) = camera.project(*p) {
                dot(&mut scene.canvas, x, y, OBSERVED);
            }
        }
        scene.canvas.text(6, 6, &format!("{:.2} s", t as f64 / motion.fps), Rgb(40, 40, 40), 1);
        out.push(scene.canvas);
    }
    Ok(out)
}

const OBSERVED: Rgb = Rgb(20, 150, 60);
/// Motion spanning more than this (m) is rendered with a camera that follows the root.
const TRACKING_EXTENT: f64 = 3.0;
const PATH: Rgb = Rgb(230, 140, 30);

/// A filled dot of radius 3 px.
fn dot(canvas: &mut Canvas, x: f64, y: f64, c: Rgb) {
    let (cx, cy) = (x.round() as i64, y.round() as i64);
    for dy in -3i64..=3 {
        for dx in -3i64..=3 {
            if dx * dx + dy * dy <= 9 {
                canvas.blend(cx + dx, cy + dy, c, 0.9);
            }
        }
    }
}

fn min_max(v: &[f64]) -> (f64, f64) {
    (
        v.iter().cloned().fold(f64::INFINITY, f64::min),
        v.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
    )
}

/// Write an animated GIF of `motion`.
pub fn write_gif(
    path: &Path,
    model: &BodyModel,
    body: &BodyTensors,
    motion: &Motion,
    overlay: Overlay,
    device: &Device,
) -> Result<()> {
    let frames = render_frames(model, body, motion, overlay, 320, device)?;
    save_gif(path, &frames, (100.0 / motion.fps).round() as u16)
}

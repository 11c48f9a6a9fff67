//! The compact body model on the host: what `body.safetensors` + `body.json` hold, loaded with
//! every array checked (name, dtype, shape, index range) and errors naming file and field.
//!
//! Shape: `rest(β) = mean + Σ_k β_k basis_k` for vertices and bone heads alike (`betas`,
//! SMPL-like: unit variance over the sampled phenotypes, 0 = their mean). Pose (anny's
//! `local-ref` on the blender-oriented cmu_mb rig): one rotation `D_c` per bone in world axes;
//! `G_0 = D_0`, `x_0 = translation`; child `c` of `p`: `G_c = G_p D_c`,
//! `x_c = x_p + G_p (h_c - h_p)`; skinning `v' = Σ_b w_b (G_b (v - h_b) + x_b)`.

use std::path::{Path, PathBuf};

use motionkit_core::arrays::{ArrayFile, ArrayWriter};
use serde::{Deserialize, Serialize};

use crate::phenotype::{Phenotype, VARIATIONS};
use crate::{Error, Result};

pub const ARRAYS_FILE: &str = "body.safetensors";
pub const META_FILE: &str = "body.json";
pub const FORMAT: &str = "motionkit-body-v1";

/// What the exporter measured about the compact shape space.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShapeSpaceReport {
    /// Dimension of anny's exact reachable rest-shape space.
    pub exact_dims: usize,
    /// Number of `betas`.
    pub betas: usize,
    /// How phenotypes were drawn for the PCA.
    pub sampling: String,
    pub samples: usize,
    /// Fraction of the vertex variance of the sampled shapes the betas explain.
    pub explained_variance: f64,
    /// Held-out phenotypes projected onto the betas: RMS and worst vertex error (mm).
    pub heldout_rms_mm: f64,
    pub heldout_max_mm: f64,
    /// Explained fraction for 1..=betas components.
    pub cumulative_explained: Vec<f64>,
}

/// `body.json`: names, tree, maps and provenance.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BodyMeta {
    pub format: String,
    pub rig: String,
    pub bone_names: Vec<String>,
    /// Parent of each bone (`-1` for the root); parents precede children.
    pub bone_parents: Vec<i64>,
    /// SMPL's 22 joint names and the bone each maps onto.
    pub smpl22_names: Vec<String>,
    pub smpl22_bones: Vec<usize>,
    /// The 23 keypoints (17 COCO + big toe, small toe, heel per foot).
    pub keypoint_names: Vec<String>,
    pub phenotype_labels: Vec<String>,
    pub shape: ShapeSpaceReport,
    pub units: String,
    pub up: String,
    pub forward: String,
    pub left: String,
    pub source: String,
    pub licence: String,
}

/// The body model's host arrays (`f32`, row-major).
#[derive(Clone, Debug)]
pub struct BodyModel {
    pub meta: BodyMeta,
    /// Mean rest vertices `[V, 3]`.
    pub vertices: Vec<f32>,
    /// Triangles `[F, 3]`.
    pub faces: Vec<u32>,
    /// Skinning influences per vertex `[V, K]` (bone index, weight; rows sum to 1).
    pub skin_bones: Vec<u32>,
    pub skin_weights: Vec<f32>,
    pub influences: usize,
    /// Mean rest bone heads `[B, 3]`.
    pub heads: Vec<f32>,
    /// Shape basis `[S, V, 3]` and `[S, B, 3]`.
    pub vertex_basis: Vec<f32>,
    pub head_basis: Vec<f32>,
    /// Keypoint regressor as sparse rows: (keypoint, vertex, weight), each row summing to 1.
    pub keypoint_rows: Vec<u32>,
    pub keypoint_vertices: Vec<u32>,
    pub keypoint_weights: Vec<f32>,
    /// Phenotype sliders -> betas: target mask `[624, 26]`, projection of target weights onto
    /// anny's exact coefficients `[624, r]`, their mean `[r]`, and `betas = (c - mean) M`
    /// with `M` `[r, S]`.
    pub phenotype_mask: Vec<f32>,
    pub phenotype_projection: Vec<f32>,
    pub coefficient_mean: Vec<f32>,
    pub coefficients_to_betas: Vec<f32>,
    /// `c = mean + β N`, `N` `[S, r]` (how the betas sit in anny's exact space).
    pub betas_to_coefficients: Vec<f32>,
}

impl BodyModel {
    pub fn vertex_count(&self) -> usize {
        self.vertices.len() / 3
    }
    pub fn bone_count(&self) -> usize {
        self.meta.bone_names.len()
    }
    pub fn beta_count(&self) -> usize {
        self.meta.shape.betas
    }
    pub fn keypoint_count(&self) -> usize {
        self.meta.keypoint_names.len()
    }
    fn exact_dims(&self) -> usize {
        self.coefficient_mean.len()
    }

    /// Index of a bone by name.
    pub fn bone(&self, name: &str) -> Option<usize> {
        self.meta.bone_names.iter().position(|n| n == name)
    }

    /// The betas closest to a phenotype (its exact anny shape projected onto the betas).
    pub fn betas_of_phenotype(&self, p: &Phenotype) -> Vec<f64> {
        let r = self.exact_dims();
        let s = self.beta_count();
        let w = p.target_weights(&self.phenotype_mask);
        let mut c = vec![0.0f64; r];
        for (k, wk) in w.iter().enumerate() {
            if *wk != 0.0 {
                for i in 0..r {
                    c[i] += wk * self.phenotype_projection[k * r + i] as f64;
                }
            }
        }
        (0..s)
            .map(|j| {
                (0..r)
                    .map(|i| {
                        (c[i] - self.coefficient_mean[i] as f64)
                            * self.coefficients_to_betas[i * s + j] as f64
                    })
                    .sum()
            })
            .collect()
    }

    /// Rest bone heads `[B, 3]` at `betas` (host, `f64`).
    pub fn rest_heads(&self, betas: &[f64]) -> Vec<[f64; 3]> {
        let b = self.bone_count();
        (0..b)
            .map(|i| {
                let mut h = [0.0; 3];
                for a in 0..3 {
                    h[a] = self.heads[i * 3 + a] as f64
                        + betas
                            .iter()
                            .enumerate()
                            .map(|(k, bk)| bk * self.head_basis[(k * b + i) * 3 + a] as f64)
                            .sum::<f64>();
                }
                h
            })
            .collect()
    }

    /// Load `body.safetensors` + `body.json` from `dir`, checking every array.
    pub fn load(dir: &Path) -> Result<BodyModel> {
        let meta_path = dir.join(META_FILE);
        let text = motionkit_base::fs::read_text(&meta_path)?;
        let meta: BodyMeta = serde_json::from_str(&text).map_err(|e| {
            Error::invalid(meta_path.display(), format!("not a body description: {e}"))
        })?;
        check_meta(&meta, &meta_path)?;
        let f = ArrayFile::read(&dir.join(ARRAYS_FILE))?;
        if f.metadata("format") != Some(FORMAT) {
            return Err(Error::invalid(
                f.path().display(),
                format!("metadata 'format' is not '{FORMAT}'"),
            ));
        }
        let b = meta.bone_names.len();
        let s = meta.shape.betas;
        let (vshape, vertices) = f.f32("vertices", &[None, Some(3)])?;
        let v = vshape[0];
        let (_, faces) = f.indices("faces", &[None, Some(3)], v)?;
        let (kshape, skin_bones) = f.indices("skin_bones", &[Some(v), None], b)?;
        let k = kshape[1];
        let (_, skin_weights) = f.f32("skin_weights", &[Some(v), Some(k)])?;
        for (i, row) in skin_weights.chunks_exact(k).enumerate() {
            let sum: f32 = row.iter().sum();
            if (sum - 1.0).abs() > 1e-4 || row.iter().any(|w| *w < 0.0) {
                return Err(Error::invalid(
                    format!("{}: array 'skin_weights'", f.path().display()),
                    format!("row {i} has negative weights or sums to {sum}, expected 1"),
                ));
            }
        }
        let (_, heads) = f.f32("heads", &[Some(b), Some(3)])?;
        let (_, vertex_basis) = f.f32("vertex_basis", &[Some(s), Some(v), Some(3)])?;
        let (_, head_basis) = f.f32("head_basis", &[Some(s), Some(b), Some(3)])?;
        let nk = meta.keypoint_names.len();
        let (rshape, keypoint_rows) = f.indices("keypoint_rows", &[None], nk)?;
        let nnz = rshape[0];
        let (_, keypoint_vertices) = f.indices("keypoint_vertices", &[Some(nnz)], v)?;
        let (_, keypoint_weights) = f.f32("keypoint_weights", &[Some(nnz)])?;
        let (mshape, phenotype_mask) = f.f32("phenotype_mask", &[None, Some(VARIATIONS)])?;
        let targets = mshape[0];
        let (pshape, phenotype_projection) =
            f.f32("phenotype_projection", &[Some(targets), None])?;
        let r = pshape[1];
        let (_, coefficient_mean) = f.f32("coefficient_mean", &[Some(r)])?;
        let (_, coefficients_to_betas) = f.f32("coefficients_to_betas", &[Some(r), Some(s)])?;
        let (_, betas_to_coefficients) = f.f32("betas_to_coefficients", &[Some(s), Some(r)])?;
        let u32s = |v: Vec<usize>| v.into_iter().map(|x| x as u32).collect::<Vec<u32>>();
        Ok(BodyModel {
            meta,
            vertices,
            faces: u32s(faces),
            skin_bones: u32s(skin_bones),
            skin_weights,
            influences: k,
            heads,
            vertex_basis,
            head_basis,
            keypoint_rows: u32s(keypoint_rows),
            keypoint_vertices: u32s(keypoint_vertices),
            keypoint_weights,
            phenotype_mask,
            phenotype_projection,
            coefficient_mean,
            coefficients_to_betas,
            betas_to_coefficients,
        })
    }

    /// Write the model into `dir` (each file atomically).
    pub fn save(&self, dir: &Path) -> Result<()> {
        let (v, b, s) = (self.vertex_count(), self.bone_count(), self.beta_count());
        let r = self.exact_dims();
        let i32s = |x: &[u32]| x.iter().map(|&v| v as i32).collect::<Vec<i32>>();
        let mut w = ArrayWriter::new();
        w.metadata("format", FORMAT)
            .f32("vertices", &[v, 3], &self.vertices)
            .i32("faces", &[self.faces.len() / 3, 3], &i32s(&self.faces))
            .i32("skin_bones", &[v, self.influences], &i32s(&self.skin_bones))
            .f32("skin_weights", &[v, self.influences], &self.skin_weights)
            .f32("heads", &[b, 3], &self.heads)
            .f32("vertex_basis", &[s, v, 3], &self.vertex_basis)
            .f32("head_basis", &[s, b, 3], &self.head_basis)
            .i32("keypoint_rows", &[self.keypoint_rows.len()], &i32s(&self.keypoint_rows))
            .i32(
                "keypoint_vertices",
                &[self.keypoint_vertices.len()],
                &i32s(&self.keypoint_vertices),
            )
            .f32("keypoint_weights", &[self.keypoint_weights.len()], &self.keypoint_weights)
            .f32(
                "phenotype_mask",
                &[self.phenotype_mask.len() / VARIATIONS, VARIATIONS],
                &self.phenotype_mask,
            )
            .f32(
                "phenotype_projection",
                &[self.phenotype_projection.len() / r, r],
                &self.phenotype_projection,
            )
            .f32("coefficient_mean", &[r], &self.coefficient_mean)
            .f32("coefficients_to_betas", &[r, s], &self.coefficients_to_betas)
            .f32("betas_to_coefficients", &[s, r], &self.betas_to_coefficients);
        w.write(&dir.join(ARRAYS_FILE))?;
        let json = serde_json::to_string_pretty(&self.meta).expect("body meta serializes");
        motionkit_base::fs::write_atomic(&dir.join(META_FILE), json.as_bytes())
    }
}

/// The tree and maps in `body.json` are consistent.
fn check_meta(m: &BodyMeta, path: &Path) -> Result<()> {
    let at = |field: &str| format!("{}: field '{field}'", path.display());
    if m.format != FORMAT {
        return Err(Error::invalid(at("format"), format!("'{}', expected '{FORMAT}'", m.format)));
    }
    let b = m.bone_names.len();
    if b == 0 || m.bone_parents.len() != b {
        return Err(Error::invalid(
            at("bone_parents"),
            format!("{} entries for {b} bones", m.bone_parents.len()),
        ));
    }
    for (c, &p) in m.bone_parents.iter().enumerate() {
        let ok = if c == 0 { p == -1 } else { p >= 0 && (p as usize) < c };
        if !ok {
            return Err(Error::invalid(
                at("bone_parents"),
                format!(
                    "bone {c} has parent {p}; expected the root first (-1) and parents before children"
                ),
            ));
        }
    }
    if m.smpl22_names.len() != 22
        || m.smpl22_bones.len() != 22
        || m.smpl22_bones.iter().any(|&i| i >= b)
    {
        return Err(Error::invalid(at("smpl22_bones"), "expected 22 names and 22 bone indices"));
    }
    if m.shape.betas == 0 {
        return Err(Error::invalid(at("shape.betas"), "expected at least one beta"));
    }
    Ok(())
}

/// The directory of the shipped default model (the asset `models/body`, found as
/// `motionkit_base::assets` says), or `$MOTIONKIT_BODY` when set.
pub fn default_dir() -> PathBuf {
    if let Some(p) = std::env::var_os("MOTIONKIT_BODY") {
        return PathBuf::from(p);
    }
    motionkit_base::assets::resolve(Path::new("models/body"))
}

//! `motionkit body export`: motionkit's compact body model from anny's full cmu_mb export
//! (`anny_cmu_mb.safetensors` + `.json`, as `tools/bodydata/setup_bodydata.sh` writes them from
//! the anny 0.6.2 wheel).
//!
//! anny's reachable rest shapes span an exact `r`-dimensional space (`r = 135` for cmu_mb):
//! `V = T + Σ_i c_i B_i` with coefficients `c = w P` of the 624 target weights `w` of a
//! phenotype. The export draws phenotypes, runs a PCA of the resulting vertex positions (in
//! the plain vertex metric, through the Gram matrix `G = B Bᵀ`) and keeps the leading
//! directions as unit-variance `betas`; it measures what they explain on held-out phenotypes.

use std::path::Path;

use motionkit_base::Rng;
use motionkit_core::arrays::ArrayFile;
use motionkit_core::linalg::{backward_solve_transposed, cholesky, symmetric_eigen};
use serde::Deserialize;

use crate::model::{BodyMeta, BodyModel, FORMAT, ShapeSpaceReport};
use crate::phenotype::{FAMILIES, Phenotype, VARIATIONS};
use crate::{Error, Result};

/// Options of the export.
#[derive(Clone, Debug)]
pub struct ExportConfig {
    /// Number of betas kept.
    pub betas: usize,
    /// Phenotypes drawn for the PCA, and held out for the error report.
    pub samples: usize,
    pub heldout: usize,
    pub seed: u64,
}

impl Default for ExportConfig {
    fn default() -> Self {
        ExportConfig { betas: 16, samples: 20_000, heldout: 300, seed: 0 }
    }
}

/// How phenotypes are drawn: child to old, every other slider over its whole range.
pub const SAMPLING: &str = "gender, muscle, weight, height, proportions ~ U[0, 1]; age ~ U[1/3, 1] (child to old, no babies)";

fn draw_phenotype(rng: &mut Rng) -> Phenotype {
    Phenotype {
        gender: rng.uniform(0.0, 1.0),
        age: rng.uniform(1.0 / 3.0, 1.0),
        muscle: rng.uniform(0.0, 1.0),
        weight: rng.uniform(0.0, 1.0),
        height: rng.uniform(0.0, 1.0),
        proportions: rng.uniform(0.0, 1.0),
    }
}

#[derive(Deserialize)]
struct AnnyMeta {
    rig: String,
    bone_labels: Vec<String>,
    bone_parents: Vec<i64>,
    variation_labels: Vec<String>,
    coco_labels: Vec<String>,
    smpl22_labels: Vec<String>,
    smpl22_bone_indices: Vec<usize>,
    anny_version: String,
}

/// anny's full export, read and checked.
struct AnnyExport {
    meta: AnnyMeta,
    template: Vec<f32>,
    faces: Vec<usize>,
    blendshapes: Vec<f32>,
    heads: Vec<f32>,
    head_blendshapes: Vec<f32>,
    skin_bones: Vec<usize>,
    skin_weights: Vec<f32>,
    influences: usize,
    mask: Vec<f32>,
    projection: Vec<f32>,
    coco_indices: Vec<usize>,
    coco_weights: Vec<f32>,
    r: usize,
}

fn read_anny(dir: &Path) -> Result<AnnyExport> {
    let meta_path = dir.join("anny_cmu_mb.json");
    let meta: AnnyMeta = serde_json::from_str(&motionkit_base::fs::read_text(&meta_path)?)
        .map_err(|e| {
            Error::invalid(meta_path.display(), format!("not anny's export description: {e}"))
        })?;
    if meta.rig != "cmu_mb" {
        return Err(Error::invalid(
            format!("{}: field 'rig'", meta_path.display()),
            format!("'{}', expected 'cmu_mb'", meta.rig),
        ));
    }
    let labels: Vec<&str> = FAMILIES.iter().flat_map(|(_, l)| l.iter().copied()).collect();
    if meta.variation_labels != labels {
        return Err(Error::invalid(
            format!("{}: field 'variation_labels'", meta_path.display()),
            format!("expected anny 0.6.2's 26 variations {labels:?}"),
        ));
    }
    let f = ArrayFile::read(&dir.join("anny_cmu_mb.safetensors"))?;
    let b = meta.bone_labels.len();
    let (vs, template) = f.f32("template_vertices", &[None, Some(3)])?;
    let v = vs[0];
    let (_, faces) = f.indices("faces", &[None, Some(3)], v)?;
    let (bs, blendshapes) = f.f32("blendshapes", &[None, Some(v), Some(3)])?;
    let r = bs[0];
    let (_, heads) = f.f32("template_bone_heads", &[Some(b), Some(3)])?;
    let (_, head_blendshapes) = f.f32("bone_heads_blendshapes", &[Some(r), Some(b), Some(3)])?;
    let (ks, skin_bones) = f.indices("vertex_bone_indices", &[Some(v), None], b)?;
    let (_, skin_weights) = f.f32("vertex_bone_weights", &[Some(v), Some(ks[1])])?;
    let (ms, mask) = f.f32("phenotype_mask", &[None, Some(VARIATIONS)])?;
    let (_, projection) = f.f32("phenotype_projection", &[Some(ms[0]), Some(r)])?;
    let nk = meta.coco_labels.len();
    let (cs, coco_indices) = f.indices("coco_indices", &[Some(nk), None], v)?;
    let (_, coco_weights) = f.f32("coco_weights", &[Some(nk), Some(cs[1])])?;
    Ok(AnnyExport {
        meta,
        template,
        faces,
        blendshapes,
        heads,
        head_blendshapes,
        skin_bones,
        skin_weights,
        influences: ks[1],
        mask,
        projection,
        coco_indices,
        coco_weights,
        r,
    })
}

/// anny coefficients `c = w P` of a phenotype.
fn coefficients(a: &AnnyExport, p: &Phenotype) -> Vec<f64> {
    let w = p.target_weights(&a.mask);
    let mut c = vec![0.0; a.r];
    for (k, wk) in w.iter().enumerate().filter(|(_, w)| **w != 0.0) {
        for i in 0..a.r {
            c[i] += wk * a.projection[k * a.r + i] as f64;
        }
    }
    c
}

/// `Σ_i c_i rows_i` for `rows` `[r, n]`.
fn combine(c: &[f64], rows: &[f32], n: usize) -> Vec<f64> {
    let mut out = vec![0.0; n];
    for (i, ci) in c.iter().enumerate() {
        for (o, x) in out.iter_mut().zip(&rows[i * n..(i + 1) * n]) {
            *o += ci * *x as f64;
        }
    }
    out
}

/// The shape-space PCA: mean coefficients, eigenvalues, and `a_k` (`G`-orthonormal).
struct Pca {
    mean: Vec<f64>,
    values: Vec<f64>,
    /// `a_k` rows `[r, r]`, in decreasing eigenvalue order.
    directions: Vec<f64>,
    gram: Vec<f64>,
}

fn shape_pca(a: &AnnyExport, cfg: &ExportConfig) -> Result<Pca> {
    let r = a.r;
    let n3 = a.template.len();
    let mut gram = vec![0.0; r * r];
    for i in 0..r {
        for j in 0..=i {
            let bi = &a.blendshapes[i * n3..(i + 1) * n3];
            let bj = &a.blendshapes[j * n3..(j + 1) * n3];
            let g: f64 = bi.iter().zip(bj).map(|(x, y)| *x as f64 * *y as f64).sum();
            gram[i * r + j] = g;
            gram[j * r + i] = g;
        }
    }
    let mut rng = Rng::derive(cfg.seed, 0xb0d7);
    let samples: Vec<Vec<f64>> =
        (0..cfg.samples).map(|_| coefficients(a, &draw_phenotype(&mut rng))).collect();
    let n = samples.len() as f64;
    let mean: Vec<f64> = (0..r).map(|i| samples.iter().map(|c| c[i]).sum::<f64>() / n).collect();
    let mut cov = vec![0.0; r * r];
    for c in &samples {
        let d: Vec<f64> = c.iter().zip(&mean).map(|(x, m)| x - m).collect();
        for i in 0..r {
            for j in 0..r {
                cov[i * r + j] += d[i] * d[j] / n;
            }
        }
    }
    let l = cholesky(&gram, r).ok_or_else(|| {
        Error::invalid(
            "anny export: blendshapes",
            "the shape basis is rank-deficient (Gram matrix not positive definite)",
        )
    })?;
    // M = Lᵀ C L
    let mut cl = vec![0.0; r * r];
    for i in 0..r {
        for j in 0..r {
            cl[i * r + j] = (j..r).map(|k| cov[i * r + k] * l[k * r + j]).sum();
        }
    }
    let mut m = vec![0.0; r * r];
    for i in 0..r {
        for j in 0..r {
            m[i * r + j] = (i..r).map(|k| l[k * r + i] * cl[k * r + j]).sum();
        }
    }
    let eig = symmetric_eigen(&m, r);
    let mut directions = Vec::with_capacity(r * r);
    for k in 0..r {
        directions.extend(backward_solve_transposed(&l, &eig.vectors[k * r..(k + 1) * r], r));
    }
    Ok(Pca { mean, values: eig.values.iter().map(|v| v.max(0.0)).collect(), directions, gram })
}

/// Export the compact model from anny's full export in `anny_dir`.
pub fn export(anny_dir: &Path, cfg: &ExportConfig) -> Result<BodyModel> {
    let a = read_anny(anny_dir)?;
    let (r, s) = (a.r, cfg.betas);
    if s == 0 || s > r {
        return Err(Error::invalid("--betas", format!("{s}, expected 1..={r}")));
    }
    let pca = shape_pca(&a, cfg)?;
    let n3 = a.template.len();
    let b3 = a.heads.len();
    // betas_to_coefficients: n_k = sqrt(λ_k) a_k ; coefficients_to_betas: G a_k / sqrt(λ_k)
    let mut to_coeff = vec![0.0f64; s * r];
    let mut to_betas = vec![0.0f64; r * s];
    for k in 0..s {
        let sd = pca.values[k].sqrt();
        let ak = &pca.directions[k * r..(k + 1) * r];
        for i in 0..r {
            to_coeff[k * r + i] = sd * ak[i];
            let g_a: f64 = (0..r).map(|j| pca.gram[i * r + j] * ak[j]).sum();
            to_betas[i * s + k] = g_a / sd;
        }
    }
    let mean_vertices = combine(&pca.mean, &a.blendshapes, n3);
    let mean_heads = combine(&pca.mean, &a.head_blendshapes, b3);
    let mut vertex_basis = Vec::with_capacity(s * n3);
    let mut head_basis = Vec::with_capacity(s * b3);
    for k in 0..s {
        vertex_basis.extend(combine(&to_coeff[k * r..(k + 1) * r], &a.blendshapes, n3));
        head_basis.extend(combine(&to_coeff[k * r..(k + 1) * r], &a.head_blendshapes, b3));
    }
    let total: f64 = pca.values.iter().sum();
    let cumulative: Vec<f64> =
        (1..=s).map(|k| pca.values[..k].iter().sum::<f64>() / total).collect();
    let (rms, worst) = heldout_error(&a, &pca, &to_coeff, &to_betas, cfg);
    let nk = a.meta.coco_labels.len();
    let support = a.coco_weights.len() / nk;
    let (mut rows, mut verts, mut weights) = (Vec::new(), Vec::new(), Vec::new());
    for k in 0..nk {
        for j in 0..support {
            let w = a.coco_weights[k * support + j];
            if w > 0.0 {
                rows.push(k as u32);
                verts.push(a.coco_indices[k * support + j] as u32);
                weights.push(w);
            }
        }
    }
    let meta = BodyMeta {
        format: FORMAT.to_string(),
        rig: "cmu_mb".to_string(),
        bone_names: a.meta.bone_labels.clone(),
        bone_parents: a.meta.bone_parents.clone(),
        smpl22_names: a.meta.smpl22_labels.clone(),
        smpl22_bones: a.meta.smpl22_bone_indices.clone(),
        keypoint_names: a.meta.coco_labels.clone(),
        phenotype_labels: Phenotype::LABELS.iter().map(|s| s.to_string()).collect(),
        shape: ShapeSpaceReport {
            exact_dims: r,
            betas: s,
            sampling: SAMPLING.to_string(),
            samples: cfg.samples,
            explained_variance: cumulative[s - 1],
            heldout_rms_mm: rms * 1000.0,
            heldout_max_mm: worst * 1000.0,
            cumulative_explained: cumulative,
        },
        units: "metres".to_string(),
        up: "+Z".to_string(),
        forward: "-Y".to_string(),
        left: "+X".to_string(),
        source: format!(
            "anny {} (rig cmu_mb, topology anny), exported by `motionkit body export`",
            a.meta.anny_version
        ),
        licence: "anny code Apache-2.0; MakeHuman assets (mesh, targets, rig, weights) CC0 1.0"
            .to_string(),
    };
    let f32s = |v: &[f64]| v.iter().map(|x| *x as f32).collect::<Vec<f32>>();
    let add = |base: &[f32], d: &[f64]| {
        base.iter().zip(d).map(|(x, y)| (*x as f64 + y) as f32).collect::<Vec<f32>>()
    };
    Ok(BodyModel {
        meta,
        vertices: add(&a.template, &mean_vertices),
        faces: a.faces.iter().map(|&i| i as u32).collect(),
        skin_bones: a.skin_bones.iter().map(|&i| i as u32).collect(),
        skin_weights: a.skin_weights.clone(),
        influences: a.influences,
        heads: add(&a.heads, &mean_heads),
        vertex_basis: f32s(&vertex_basis),
        head_basis: f32s(&head_basis),
        keypoint_rows: rows,
        keypoint_vertices: verts,
        keypoint_weights: weights,
        phenotype_mask: a.mask.clone(),
        phenotype_projection: a.projection.clone(),
        coefficient_mean: f32s(&pca.mean),
        coefficients_to_betas: f32s(&to_betas),
        betas_to_coefficients: f32s(&to_coeff),
    })
}

/// RMS and worst per-vertex error (m) of held-out phenotypes reconstructed from their betas.
fn heldout_error(
    a: &AnnyExport,
    pca: &Pca,
    to_coeff: &[f64],
    to_betas: &[f64],
    cfg: &ExportConfig,
) -> (f64, f64) {
    let (r, s) = (a.r, cfg.betas);
    let n3 = a.template.len();
    let mut rng = Rng::derive(cfg.seed, 0xb0d8);
    let (mut sum_sq, mut count, mut worst) = (0.0f64, 0usize, 0.0f64);
    for _ in 0..cfg.heldout {
        let c = coefficients(a, &draw_phenotype(&mut rng));
        let d: Vec<f64> = c.iter().zip(&pca.mean).map(|(x, m)| x - m).collect();
        let beta: Vec<f64> =
            (0..s).map(|k| (0..r).map(|i| d[i] * to_betas[i * s + k]).sum()).collect();
        // residual coefficients q = d - Σ β_k n_k
        let q: Vec<f64> = (0..r)
            .map(|i| d[i] - (0..s).map(|k| beta[k] * to_coeff[k * r + i]).sum::<f64>())
            .collect();
        let e = combine(&q, &a.blendshapes, n3);
        for v in e.chunks_exact(3) {
            let sq = v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
            sum_sq += sq;
            worst = worst.max(sq.sqrt());
            count += 1;
        }
    }
    ((sum_sq / count.max(1) as f64).sqrt(), worst)
}

//! `motionkit body ...`: the open body model (export from anny, inspect, write meshes).

use std::path::PathBuf;

use clap::{Args, Subcommand};
use motionkit_body::export::{ExportConfig, export};
use motionkit_body::model::{self, BodyModel};
use motionkit_body::{BodyTensors, Phenotype};

use crate::ui::Ctx;

#[derive(Subcommand, Debug)]
pub enum BodyCmd {
    /// Build motionkit's compact body model (body.safetensors + body.json) from anny's full
    /// cmu_mb export, as tools/bodydata/setup_bodydata.sh writes it from the anny 0.6.2 wheel.
    Export(ExportArgs),
    /// Print the model's bones, SMPL-22 map, keypoints and shape-space report.
    Info(InfoArgs),
    /// Write the rest mesh (reference A-pose) of a shape as OBJ or PLY.
    Mesh(MeshArgs),
}

#[derive(Args, Debug)]
pub struct ExportArgs {
    /// Directory holding anny_cmu_mb.safetensors and anny_cmu_mb.json.
    #[arg(long)]
    anny: PathBuf,
    /// Output directory of the compact model.
    #[arg(long)]
    out: PathBuf,
    /// Number of betas (PCA components of the reachable shapes).
    #[arg(long, default_value_t = 16)]
    betas: usize,
    /// Phenotypes drawn for the PCA.
    #[arg(long, default_value_t = 20_000)]
    samples: usize,
    /// Replace a model already in --out.
    #[arg(long)]
    force: bool,
}

#[derive(Args, Debug)]
pub struct InfoArgs {
    /// Body model directory.
    #[arg(long, default_value = "models/body", value_parser = crate::ui::body_path)]
    model: PathBuf,
}

#[derive(Args, Debug)]
pub struct MeshArgs {
    #[arg(long, default_value = "models/body", value_parser = crate::ui::body_path)]
    model: PathBuf,
    /// Comma-separated betas (missing ones are 0), e.g. "1.5,-0.5".
    #[arg(long, conflicts_with = "phenotype")]
    betas: Option<String>,
    /// Phenotype sliders in [0, 1], e.g. "gender=1,age=0.7,height=0.8" (others 0.5).
    #[arg(long)]
    phenotype: Option<String>,
    /// Output file (.obj or .ply).
    #[arg(long)]
    out: PathBuf,
}

pub fn run(cmd: BodyCmd, ctx: &Ctx) -> anyhow::Result<()> {
    match cmd {
        BodyCmd::Export(a) => run_export(a, ctx),
        BodyCmd::Info(a) => run_info(a),
        BodyCmd::Mesh(a) => run_mesh(a, ctx),
    }
}

fn run_export(a: ExportArgs, ctx: &Ctx) -> anyhow::Result<()> {
    if a.out.join(model::META_FILE).exists() && !a.force {
        anyhow::bail!(
            "{}: a body model is already there (pass --force to replace it)",
            a.out.display()
        );
    }
    let cfg =
        ExportConfig { betas: a.betas, samples: a.samples, seed: ctx.seed, ..Default::default() };
    let m = export(&a.anny, &cfg)?;
    m.save(&a.out)?;
    let s = &m.meta.shape;
    println!(
        "wrote {}: {} vertices, {} triangles, {} bones, {} keypoints",
        a.out.display(),
        m.vertex_count(),
        m.faces.len() / 3,
        m.bone_count(),
        m.keypoint_count()
    );
    println!(
        "shape: {} betas explain {:.4}% of the vertex variance of anny's {}-dimensional space ({}); held-out error RMS {:.2} mm, max {:.2} mm",
        s.betas,
        100.0 * s.explained_variance,
        s.exact_dims,
        s.sampling,
        s.heldout_rms_mm,
        s.heldout_max_mm
    );
    Ok(())
}

fn run_info(a: InfoArgs) -> anyhow::Result<()> {
    let m = BodyModel::load(&a.model)?;
    println!("{} ({}), {}", a.model.display(), m.meta.rig, m.meta.source);
    println!("licence: {}", m.meta.licence);
    println!(
        "{} vertices, {} triangles, {} skinning influences per vertex",
        m.vertex_count(),
        m.faces.len() / 3,
        m.influences
    );
    println!("bones (parent):");
    for (i, name) in m.meta.bone_names.iter().enumerate() {
        let p = m.meta.bone_parents[i];
        let parent = if p < 0 { "-".to_string() } else { m.meta.bone_names[p as usize].clone() };
        println!("  {i:2} {name:<18} {parent}");
    }
    println!("SMPL-22 joints:");
    for (n, b) in m.meta.smpl22_names.iter().zip(&m.meta.smpl22_bones) {
        println!("  {n:<15} -> {}", m.meta.bone_names[*b]);
    }
    println!("keypoints: {}", m.meta.keypoint_names.join(", "));
    let s = &m.meta.shape;
    println!(
        "shape: {} betas of anny's {} exact dimensions, explained variance {:.4}% (held-out RMS {:.2} mm, max {:.2} mm); sampled {}",
        s.betas,
        s.exact_dims,
        100.0 * s.explained_variance,
        s.heldout_rms_mm,
        s.heldout_max_mm,
        s.sampling
    );
    Ok(())
}

pub(crate) fn parse_phenotype(text: &str) -> anyhow::Result<Phenotype> {
    let mut v = Phenotype::default().values();
    for part in text.split(',').filter(|p| !p.trim().is_empty()) {
        let (k, val) = part
            .split_once('=')
            .ok_or_else(|| anyhow::anyhow!("--phenotype: '{part}', expected name=value"))?;
        let i = Phenotype::LABELS.iter().position(|l| *l == k.trim()).ok_or_else(|| {
            anyhow::anyhow!(
                "--phenotype: unknown slider '{}', expected one of {}",
                k.trim(),
                Phenotype::LABELS.join(", ")
            )
        })?;
        v[i] = val
            .trim()
            .parse()
            .map_err(|_| anyhow::anyhow!("--phenotype: {k} = '{val}' is not a number"))?;
    }
    let p = Phenotype::from_values(v);
    p.validate("--phenotype")?;
    Ok(p)
}

fn run_mesh(a: MeshArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let m = BodyModel::load(&a.model)?;
    let betas = match (&a.betas, &a.phenotype) {
        (Some(text), _) => {
            let mut b = vec![0.0; m.beta_count()];
            for (i, part) in text.split(',').enumerate() {
                if i >= b.len() {
                    anyhow::bail!("--betas: more than the model's {} betas", m.beta_count());
                }
                b[i] = part
                    .trim()
                    .parse()
                    .map_err(|_| anyhow::anyhow!("--betas: '{part}' is not a number"))?;
            }
            b
        }
        (None, Some(p)) => m.betas_of_phenotype(&parse_phenotype(p)?),
        (None, None) => vec![0.0; m.beta_count()],
    };
    let body = BodyTensors::new(&m, &ctx.device);
    let bt = motionkit_core::backend::tensor_f64(betas.clone(), [1, betas.len()], &ctx.device);
    let v = motionkit_core::backend::to_vec(body.rest_vertices(bt));
    let ext = a.out.extension().and_then(|e| e.to_str()).unwrap_or("");
    match ext {
        "obj" => motionkit_data::mesh::write_obj(&a.out, &v, &m.faces)?,
        "ply" => motionkit_data::mesh::write_ply(&a.out, &v, None, &m.faces)?,
        _ => anyhow::bail!("--out {}: expected a .obj or .ply file", a.out.display()),
    }
    let zs: Vec<f32> = v.chunks_exact(3).map(|p| p[2]).collect();
    let height =
        zs.iter().cloned().fold(f32::MIN, f32::max) - zs.iter().cloned().fold(f32::MAX, f32::min);
    let shown: Vec<String> = betas.iter().map(|b| format!("{b:.2}")).collect();
    println!("wrote {} (stature {:.3} m; betas {})", a.out.display(), height, shown.join(","));
    Ok(())
}

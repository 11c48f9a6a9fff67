//! The pedestrian-forecasting protocol that prediction users compare on, on any scenes:
//! best-of-N minADE / minFDE beside the agent collision rate and the realism EMDs of
//! Table 5.1, for TRACE checkpoints, the VAE baseline and constant velocity.
//!
//! Two window settings ([`Protocol`]):
//! - [`Protocol::EthUcy`], the ETH/UCY benchmark's: 8 observed and 12 predicted positions at
//!   2.5 Hz (3.2 s seen, 4.8 s predicted). The models see only the 8 observed positions of
//!   every pedestrian, interpolated onto their 10 Hz history by cubic Hermite as the importer
//!   resamples recordings (earlier frames are unavailable), and their 10 Hz futures are scored
//!   at the 12 protocol times.
//! - [`Protocol::Thesis`], the model's own window: the full 10 Hz history (3 s) and horizon
//!   (5.2 s), every step scored.
//!
//! A window starts at every `stride` frames of each scene where the protocol's whole span fits;
//! the pedestrians scored are those recorded over the whole window (the others stay in the
//! scene as neighbours, seen only up to the current frame). minADE / minFDE take, per
//! pedestrian, the best of the samples (each independently). The collision rates (per window,
//! the fraction of scored pedestrians overlapping another, and, where every scene has a map,
//! an obstacle) and the speed / acceleration histograms use each pedestrian's first sample at
//! 10 Hz, as Table 5.1 does; `recorded` is
//! the same measured on the recorded futures. Every window draws its samples from the seed and
//! its own scene name and frame, so results do not depend on which windows run together.

use motionkit_base::Rng;
use motionkit_core::backend::Device;
use motionkit_core::progress::Progress;
use motionkit_data::Scene;
use motionkit_data::ethucy::Interpolation;
use motionkit_data::scene::Track;
use motionkit_eval as ev;
use motionkit_geometry::P2;
use serde::{Deserialize, Serialize};

use super::tally::{Acc, Moment};
use crate::config::TraceConfig;
use crate::model::TraceModel;
use crate::sample::{GuideMode, PlanRequest, SampleOpts, Selection, sample_scene};
use crate::vae::{LatentOpts, VaeConfig, VaeModel, plan_scene};

/// The window setting of a forecasting evaluation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Protocol {
    /// 8 observed / 12 predicted positions at 2.5 Hz.
    EthUcy,
    /// The model's own 10 Hz history and horizon.
    Thesis,
}

/// Positions of a window: `observed` points (the last at the current frame) and `predicted`
/// points after it, `every` frames apart.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    pub observed: usize,
    pub predicted: usize,
    pub every: usize,
}

impl Window {
    /// Frames from the first observed point to the current frame.
    pub fn past_frames(&self) -> usize {
        (self.observed - 1) * self.every
    }
    /// Frames from the current frame to the last predicted point.
    pub fn future_frames(&self) -> usize {
        self.predicted * self.every
    }
}

impl std::str::FromStr for Protocol {
    type Err = String;
    fn from_str(s: &str) -> Result<Protocol, String> {
        match s {
            "eth-ucy" => Ok(Protocol::EthUcy),
            "thesis" => Ok(Protocol::Thesis),
            other => Err(format!("unknown protocol '{other}' (expected eth-ucy or thesis)")),
        }
    }
}

impl Protocol {
    pub fn label(&self) -> &'static str {
        match self {
            Protocol::EthUcy => "8/12 @ 2.5 Hz",
            Protocol::Thesis => "thesis 3.0/5.2 s @ 10 Hz",
        }
    }

    /// The window at a model's features (10 Hz, its history and horizon).
    pub fn window(&self, features: &crate::config::FeatureConfig) -> crate::Result<Window> {
        let w = match self {
            Protocol::EthUcy => {
                let every = (0.4 / features.dt).round() as usize;
                if every == 0 || ((every as f64) * features.dt - 0.4).abs() > 1e-6 {
                    return Err(crate::Error::Invalid(format!(
                        "the 8/12 protocol needs a model rate that divides 2.5 Hz; the model's step is {} s",
                        features.dt
                    )));
                }
                Window { observed: 8, predicted: 12, every }
            }
            Protocol::Thesis => {
                Window { observed: features.history, predicted: features.horizon, every: 1 }
            }
        };
        if w.future_frames() > features.horizon || w.past_frames() >= features.history {
            return Err(crate::Error::Invalid(format!(
                "the {} protocol spans {} past and {} future frames; the model sees {} and predicts {}",
                self.label(),
                w.past_frames(),
                w.future_frames(),
                features.history - 1,
                features.horizon
            )));
        }
        Ok(w)
    }
}

/// A forecaster compared in the table.
#[derive(Clone, Copy)]
pub enum Forecaster<'a> {
    ConstantVelocity,
    Vae(&'a VaeModel, &'a VaeConfig),
    Trace(&'a TraceModel, &'a TraceConfig),
}

/// A forecaster and its row label.
pub struct Method<'a> {
    pub label: String,
    pub forecaster: Forecaster<'a>,
}

#[derive(Clone, Debug)]
pub struct ForecastOpts {
    pub protocols: Vec<Protocol>,
    /// Samples per pedestrian (best-of-N).
    pub samples: usize,
    /// Denoising steps of TRACE (`None`: each checkpoint's own).
    pub steps: Option<usize>,
    /// Frames between window starts (`None`: the protocol's future span, windows that do not
    /// share predicted frames).
    pub stride: Option<usize>,
    /// At most this many windows per protocol (evenly spread over the list).
    pub max_windows: Option<usize>,
    pub seed: u64,
    /// Only the windows of this shard (their position `k` in a protocol's list has
    /// `k % N == I`).
    pub shard: motionkit_base::Shard,
}

/// One row of `table_forecast` (`null` where a column does not apply).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ForecastRow {
    pub data: String,
    pub protocol: String,
    pub method: String,
    pub windows: usize,
    /// Pedestrians scored, summed over windows.
    pub agents: usize,
    pub min_ade: Option<f64>,
    pub min_fde: Option<f64>,
    /// Only where every scene has a map (imported walls included).
    pub obstacle_collision: Option<f64>,
    pub agent_collision: Option<f64>,
    pub emd_vel: Option<f64>,
    pub emd_lon_acc: Option<f64>,
    pub emd_lat_acc: Option<f64>,
}

/// One window to forecast: a scene (and its index), its current frame, the pedestrians scored.
struct WindowAt<'a> {
    scene: &'a Scene,
    index: usize,
    t: usize,
    agents: Vec<usize>,
}

/// Every window of `scenes` under `w`, in scene then frame order.
fn windows<'a>(scenes: &'a [Scene], w: Window, stride: usize) -> Vec<WindowAt<'a>> {
    let mut out = Vec::new();
    for (index, scene) in scenes.iter().enumerate() {
        let (past, future) = (w.past_frames(), w.future_frames());
        let mut t = past;
        while t + future < scene.frames {
            let agents: Vec<usize> = (0..scene.agents.len())
                .filter(|&a| scene.agents[a].covers(t - past, t + future + 1))
                .collect();
            if !agents.is_empty() {
                out.push(WindowAt { scene, index, t, agents });
            }
            t += stride.max(1);
        }
    }
    out
}

/// What the forecasters may see at frame `t`: every track up to `t`, and under the 8/12
/// protocol only its observed points (every `w.every` frames back from `t`, at most
/// `w.observed`), interpolated onto the scene's frames by cubic Hermite as `trace data import`
/// resamples recordings.
pub fn observed_scene(scene: &Scene, t: usize, w: Window) -> Scene {
    let agents = scene
        .agents
        .iter()
        .map(|track| {
            let points: Vec<(usize, P2)> = (0..w.observed)
                .map_while(|k| {
                    let f = t.checked_sub(k * w.every)?;
                    track.at(f).map(|p| (f, p))
                })
                .collect();
            let Some(&(first, _)) = points.last() else {
                return Track { xy: Vec::new(), first_frame: 0, ..track.clone() };
            };
            let xy = if points.len() == 1 {
                vec![points[0].1]
            } else {
                // forward in time, interpolated as the importer resamples recordings
                let samples: Vec<(f64, P2)> =
                    points.iter().rev().map(|&(f, p)| (f as f64, p)).collect();
                let frames = (first..=t).map(|f| f as f64);
                motionkit_data::ethucy::interpolate(&samples, frames, Interpolation::Cubic)
            };
            Track { first_frame: first, xy, ..track.clone() }
        })
        .collect();
    Scene { frames: t + 1, agents, ..scene.clone() }
}

/// Futures `[agent][sample][step]` at the scene's rate, `steps` steps after `t`.
type Futures = Vec<Vec<Vec<P2>>>;

fn forecast_window(
    forecaster: Forecaster,
    seen: &Scene,
    at: &WindowAt,
    w: Window,
    o: &ForecastOpts,
    seed: u64,
    device: &Device,
) -> Futures {
    let steps = w.future_frames();
    let request = PlanRequest { scene: seen, frame: at.t, agents: &at.agents, goals: None };
    let world = match forecaster {
        Forecaster::ConstantVelocity => {
            // the displacement per frame between the last two observed points
            let frames = w.every as f64;
            return (at.agents.iter())
                .map(|&a| {
                    let track = &seen.agents[a];
                    let (p, q) = (track.at(at.t).unwrap(), track.at(at.t - w.every).unwrap());
                    let v = [(p[0] - q[0]) / frames, (p[1] - q[1]) / frames];
                    let future =
                        (1..=steps).map(|k| [p[0] + v[0] * k as f64, p[1] + v[1] * k as f64]);
                    vec![future.collect()]
                })
                .collect();
        }
        Forecaster::Trace(model, cfg) => {
            let opts = SampleOpts {
                samples: o.samples,
                w: 0.0,
                steps: o.steps.unwrap_or_else(|| cfg.default_sample_steps()),
                guide: vec![],
                mode: GuideMode::Off,
                noisy_alpha: None,
                sampler: None,
                selection: Selection::default(),
                seed,
            };
            sample_scene(model, cfg, &request, &opts, device).world
        }
        Forecaster::Vae(model, cfg) => {
            let opts = LatentOpts {
                samples: o.samples,
                iters: 0,
                lr: 0.0,
                prior_weight: 0.0,
                guide: vec![],
                selection: Selection::default(),
                seed,
            };
            plan_scene(model, cfg, &request, &opts, device).world
        }
    };
    world
        .into_iter()
        .map(|agent| agent.into_iter().map(|s| s.into_iter().take(steps).collect()).collect())
        .collect()
}

/// One method's sums over one window, or over windows.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct MethodTally {
    ade: Moment,
    fde: Moment,
    realism: Acc,
    windows: usize,
    agents: usize,
}

/// Signed distances to the obstacles of a scene's map (row-major, metres), for the collision
/// rate.
type Sdf = Vec<f64>;

impl MethodTally {
    fn merge(&mut self, o: &MethodTally) {
        self.ade.add(&o.ade);
        self.fde.add(&o.fde);
        self.realism.add(&o.realism);
        self.windows += o.windows;
        self.agents += o.agents;
    }

    /// Score `futures` against the recorded `truth` (one sample) at the protocol's points.
    fn add(
        &mut self,
        (at, sdf): (&WindowAt, Option<&Sdf>),
        futures: &Futures,
        truth: &Futures,
        w: Window,
        scored: bool,
    ) {
        self.windows += 1;
        self.agents += futures.len();
        let dist = |a: P2, b: P2| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
        let points: Vec<usize> = (1..=w.predicted).map(|i| i * w.every - 1).collect();
        for (samples, gt) in futures.iter().zip(truth) {
            let gt = &gt[0];
            if scored {
                let ade = |s: &Vec<P2>| {
                    points.iter().map(|&k| dist(s[k], gt[k])).sum::<f64>() / points.len() as f64
                };
                let last = *points.last().expect("at least one predicted point");
                let best = |f: &dyn Fn(&Vec<P2>) -> f64| {
                    samples.iter().map(f).fold(f64::INFINITY, f64::min)
                };
                self.ade.push(best(&ade));
                self.fde.push(best(&|s: &Vec<P2>| dist(s[last], gt[last])));
            }
        }
        let first: Vec<Vec<P2>> = futures.iter().map(|s| s[0].clone()).collect();
        self.realism.realism(at.scene, (at.t, &at.agents), &first, sdf.map(Vec::as_slice));
    }

    fn row(&self, data: &str, protocol: Protocol, method: &str, truth: &Acc) -> ForecastRow {
        let emd = |a: &[u64], b: &[u64]| Some(ev::emd_1d(&ev::normalized(a), &ev::normalized(b)));
        ForecastRow {
            data: data.to_string(),
            protocol: protocol.label().to_string(),
            method: method.to_string(),
            windows: self.windows,
            agents: self.agents,
            min_ade: self.ade.mean(),
            min_fde: self.fde.mean(),
            obstacle_collision: self.realism.obstacle.mean(),
            agent_collision: self.realism.agent.mean(),
            emd_vel: emd(&self.realism.speed, &truth.speed),
            emd_lon_acc: emd(&self.realism.lon, &truth.lon),
            emd_lat_acc: emd(&self.realism.lat, &truth.lat),
        }
    }
}

/// Measure one scene set (`data` names it) under each protocol: the tallies of the windows of
/// `o.shard` (all, for a whole run), each with `recorded` first, then every method.
pub fn tally_forecast(
    data: &str,
    scenes: &[Scene],
    methods: &[Method],
    o: &ForecastOpts,
    device: &Device,
    progress: &mut dyn Progress,
) -> crate::Result<Vec<SetTally>> {
    let features = methods
        .iter()
        .find_map(|m| match m.forecaster {
            Forecaster::Trace(_, c) => Some(&c.features),
            Forecaster::Vae(_, c) => Some(&c.features),
            Forecaster::ConstantVelocity => None,
        })
        .ok_or_else(|| crate::Error::Invalid("forecast: no TRACE or VAE model given".into()))?;
    if let Some(s) = scenes.iter().find(|s| (s.dt - features.dt).abs() > 1e-6) {
        return Err(crate::Error::invalid(
            &s.name,
            format!(
                "dt is {} s; the models run at {} s ({} Hz, the rate `trace data import` resamples to)",
                s.dt,
                features.dt,
                1.0 / features.dt
            ),
        ));
    }
    let mut sets = Vec::new();
    for &protocol in &o.protocols {
        let w = protocol.window(features)?;
        let mut list = windows(scenes, w, o.stride.unwrap_or(w.future_frames()));
        if let Some(m) = o.max_windows.filter(|&m| m < list.len()) {
            let n = list.len();
            let keep: std::collections::BTreeSet<usize> = (0..m).map(|i| i * n / m).collect();
            list = list
                .into_iter()
                .enumerate()
                .filter(|(i, _)| keep.contains(i))
                .map(|w| w.1)
                .collect();
        }
        if list.is_empty() {
            return Err(crate::Error::invalid(
                data,
                format!(
                    "no window of the {} protocol: no pedestrian is recorded over {} consecutive frames",
                    protocol.label(),
                    w.past_frames() + w.future_frames() + 1
                ),
            ));
        }
        // the obstacle column only where every scene has walls to hit
        let sdfs: Option<Vec<Sdf>> =
            scenes.iter().map(|s| s.map.as_ref().map(|m| m.occupancy.signed_distance(1))).collect();
        let windows_total = list.len();
        let mine = o.shard.select(list.iter().enumerate());
        progress.start(&format!("forecast {}", protocol.label()), mine.len() as u64);
        let mut tallies = Vec::new();
        for (index, at) in mine {
            let seen = observed_scene(at.scene, at.t, w);
            let steps = w.future_frames();
            let recorded: Futures = (at.agents.iter())
                .map(|&a| {
                    let track = &at.scene.agents[a];
                    vec![(1..=steps).map(|k| track.at(at.t + k).unwrap()).collect()]
                })
                .collect();
            let sdf = sdfs.as_ref().map(|v| &v[at.index]);
            let mut truth = MethodTally::default();
            truth.add((at, sdf), &recorded, &recorded, w, false);
            let mut window = WindowTally { index, methods: vec![truth] };
            let key = format!("{}/{}/{:?}", at.scene.name, at.t, protocol);
            let seed = Rng::for_item(o.seed, &key).next_u64();
            for m in methods {
                let futures = forecast_window(m.forecaster, &seen, at, w, o, seed, device);
                let mut t = MethodTally::default();
                t.add((at, sdf), &futures, &recorded, w, true);
                window.methods.push(t);
            }
            tallies.push(window);
            progress.inc(1);
        }
        progress.finish();
        sets.push(SetTally { data: data.to_string(), protocol, windows_total, windows: tallies });
    }
    Ok(sets)
}

/// One window's tallies: the recorded futures', then each method's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WindowTally {
    /// Position in its protocol's window list.
    pub index: usize,
    pub methods: Vec<MethodTally>,
}

/// One scene set under one protocol: its windows' tallies (all, or a shard's).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SetTally {
    pub data: String,
    pub protocol: Protocol,
    pub windows_total: usize,
    pub windows: Vec<WindowTally>,
}

impl SetTally {
    /// The rows, `recorded` first, summing the windows in order; refuses a missing or repeated
    /// window.
    pub fn rows(&self, methods: &[String]) -> crate::Result<Vec<ForecastRow>> {
        let mut windows: Vec<&WindowTally> = self.windows.iter().collect();
        windows.sort_by_key(|w| w.index);
        if windows.iter().map(|w| w.index).ne(0..self.windows_total) {
            return Err(crate::Error::Invalid(format!(
                "forecast tallies of {} of {} windows of {} under {} (a shard is missing or repeated)",
                windows.len(),
                self.windows_total,
                self.data,
                self.protocol.label()
            )));
        }
        let mut sums = vec![MethodTally::default(); methods.len() + 1];
        for w in windows {
            for (sum, t) in sums.iter_mut().zip(&w.methods) {
                sum.merge(t);
            }
        }
        let truth = sums[0].realism.clone();
        let labels = std::iter::once("recorded").chain(methods.iter().map(String::as_str));
        Ok(sums
            .iter()
            .zip(labels)
            .map(|(t, label)| t.row(&self.data, self.protocol, label, &truth))
            .collect())
    }
}

/// Everything `table_forecast` is made of (`talliesforecast.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ForecastTally {
    pub header: String,
    /// The method labels, in row order after `recorded`.
    pub methods: Vec<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<motionkit_base::Shard>,
    pub sets: Vec<SetTally>,
}

/// The file a (sharded) `trace forecast` keeps its tallies in.
pub const TALLY_FILE: &str = "talliesforecast.json";

impl ForecastTally {
    pub fn rows(&self) -> crate::Result<Vec<ForecastRow>> {
        let mut rows = Vec::new();
        for set in &self.sets {
            rows.extend(set.rows(&self.methods)?);
        }
        Ok(rows)
    }

    pub fn load(dir: &std::path::Path) -> crate::Result<ForecastTally> {
        let path = dir.join(TALLY_FILE);
        let text = motionkit_base::fs::read_text(&path)?;
        serde_json::from_str(&text).map_err(|e| {
            crate::Error::Invalid(format!(
                "{}: not the tallies of `trace forecast`: {e}",
                path.display()
            ))
        })
    }

    /// Write `talliesforecast.json` and, for a whole run, the table; returns its markdown
    /// (empty for a shard).
    pub fn write(&self, out: &std::path::Path) -> crate::Result<String> {
        std::fs::create_dir_all(out).map_err(|e| crate::Error::io(out, "create", e))?;
        let bytes = serde_json::to_vec(self).expect("tallies serialize");
        motionkit_base::fs::write_atomic(&out.join(TALLY_FILE), &bytes)?;
        if self.shard.is_some() {
            return Ok(String::new());
        }
        write(out, &self.rows()?, &self.header)
    }
}

/// Merge the N shards of one `trace forecast --shard I/N` run into `out`.
pub fn merge_shards(dirs: &[std::path::PathBuf], out: &std::path::Path) -> crate::Result<String> {
    let tallies: Vec<ForecastTally> =
        dirs.iter().map(|d| ForecastTally::load(d)).collect::<crate::Result<_>>()?;
    let first = &tallies[0];
    let shape = |t: &ForecastTally| -> Vec<(String, Protocol, usize)> {
        t.sets.iter().map(|s| (s.data.clone(), s.protocol, s.windows_total)).collect()
    };
    let same: Vec<bool> = tallies
        .iter()
        .map(|t| t.header == first.header && t.methods == first.methods && shape(t) == shape(first))
        .collect();
    let shards: Vec<_> = tallies.iter().map(|t| t.shard).collect();
    motionkit_base::shard::in_shard_order(dirs, &shards, &same, TALLY_FILE)?;
    if out.join(TALLY_FILE).exists() {
        return Err(crate::Error::Invalid(format!(
            "{}: already holds a forecast evaluation; choose another --out",
            out.display()
        )));
    }
    let sets = (0..first.sets.len())
        .map(|k| {
            let mut windows: Vec<WindowTally> =
                tallies.iter().flat_map(|t| t.sets[k].windows.iter().cloned()).collect();
            windows.sort_by_key(|w| w.index);
            SetTally { windows, ..first.sets[k].clone() }
        })
        .collect();
    ForecastTally { shard: None, sets, ..first.clone() }.write(out)
}

/// The rows of one scene set, measured whole (`o.shard` is ignored).
pub fn forecast(
    data: &str,
    scenes: &[Scene],
    methods: &[Method],
    o: &ForecastOpts,
    device: &Device,
    progress: &mut dyn Progress,
) -> crate::Result<Vec<ForecastRow>> {
    let whole = ForecastOpts { shard: motionkit_base::Shard::WHOLE, ..o.clone() };
    let labels: Vec<String> = methods.iter().map(|m| m.label.clone()).collect();
    let mut rows = Vec::new();
    for set in tally_forecast(data, scenes, methods, &whole, device, progress)? {
        rows.extend(set.rows(&labels)?);
    }
    Ok(rows)
}

/// `table_forecast.md`: `header` (what data and models), then the rows.
pub fn markdown(rows: &[ForecastRow], header: &str) -> String {
    let f = |v: Option<f64>| v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "-".into());
    let mut s = format!(
        "# Forecasting: best-of-N minADE / minFDE, collisions and realism\n\n{header}\n\n\
         | Data | Protocol | Method | Windows | Pedestrians | minADE (m) | minFDE (m) | Obstacle coll. | Agent coll. | EMD vel | EMD lon acc | EMD lat acc |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|\n"
    );
    for r in rows {
        let values = [
            r.min_ade,
            r.min_fde,
            r.obstacle_collision,
            r.agent_collision,
            r.emd_vel,
            r.emd_lon_acc,
            r.emd_lat_acc,
        ];
        let cells: Vec<String> = values.into_iter().map(f).collect();
        s.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} |\n",
            r.data,
            r.protocol,
            r.method,
            r.windows,
            r.agents,
            cells.join(" | ")
        ));
    }
    s.push_str(
        "\n`recorded` is the recorded futures measured the same way (its collision rates are the \
         data's own; its EMDs are 0 by definition). Obstacle collisions are measured only where \
         every scene has a map (`trace data import --obstacles` gives imported scenes one). minADE / minFDE: per pedestrian the best of \
         the samples, averaged over pedestrians; constant velocity has one sample. The thesis \
         reports no forecasting numbers; it evaluates TRACE by guidance (Table 5.1).\n",
    );
    s
}

/// Write `table_forecast.md` and `table_forecast.json` into `out`; returns the markdown.
pub fn write(out: &std::path::Path, rows: &[ForecastRow], header: &str) -> crate::Result<String> {
    use motionkit_base::fs::write_atomic;
    std::fs::create_dir_all(out).map_err(|e| crate::Error::io(out, "create", e))?;
    let md = markdown(rows, header);
    write_atomic(&out.join("table_forecast.md"), md.as_bytes())?;
    let json = serde_json::to_string_pretty(rows).expect("rows serialize");
    write_atomic(&out.join("table_forecast.json"), json.as_bytes())?;
    Ok(md)
}

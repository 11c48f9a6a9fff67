//! Traffic data from SUMO: run the simulator on a road network with random car and truck
//! trips, read its floating-car-data (FCD) output and cut 8 s scenes at 2 Hz.
//!
//! Tool chain (SUMO 1.15 from Debian `sumo` + `sumo-tools`, or PyPI `eclipse-sumo`):
//! `randomTrips.py` (trips with a car/truck type distribution) -> `sumo --fcd-output`
//! (routes the trips on insertion, writes every vehicle's front-bumper position, angle and
//! speed every `dt`). `netgenerate` makes synthetic grid, spider and random networks.
//!
//! Scene cutting (documented choices): a window of `past + future` frames starts every
//! `stride` frames after a warm-up; vehicles present in all its frames are kept; egos are
//! vehicles that move (max speed > 2 m/s), picked in a seeded random order at least
//! `ego_spacing` metres apart (vehicles that jump, as SUMO's teleports do, are left out of
//! the window) at the last past frame; a scene holds the ego and its
//! `max_agents - 1` nearest vehicles within `radius` metres. Splits are contiguous blocks of
//! simulated time (first 70% train, next 15% val, last 15% test) so no scene straddles two.
//!
//! Traffic densities: a run may list several trip periods (`trip_periods`); each network is
//! then simulated once per period (network `k`, period `j` with seed `seed + 1000 k + j`) and
//! the scenes of all of them share the dataset's splits. With one period, scene ids are
//! `{map}_{start}_{vehicle}`; with several, `{map}_tp{period}_{start}_{vehicle}` (the period's
//! `.` written `p`, so 1.5 s is `tp1p5`), so no two simulations' ids collide.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::process::Command;

use motionkit_base::{Rng, Shard};
use serde::{Deserialize, Serialize};

use crate::roadnet::RoadNet;
use crate::traffic::{TrafficScene, Vehicle, VehicleClass};
use crate::{Error, Result, invalid};

/// How to simulate and cut.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SumoConfig {
    /// Simulated seconds (after warm-up).
    pub duration: f64,
    pub warmup: f64,
    /// Seconds between scene frames (thesis: 0.5).
    pub dt: f64,
    /// Simulator step (s); must divide `dt`.
    pub sim_step: f64,
    /// Mean seconds between trip departures (randomTrips `-p`; smaller = denser traffic), one
    /// simulation per value. Older `dataset.toml` files name a single `trip_period`.
    #[serde(alias = "trip_period", deserialize_with = "one_or_more_periods")]
    pub trip_periods: Vec<f64>,
    pub truck_share: f64,
    pub past: usize,
    pub future: usize,
    /// Frames between window starts.
    pub stride: usize,
    pub radius: f64,
    pub max_agents: usize,
    pub min_agents: usize,
    pub ego_spacing: f64,
}

impl Default for SumoConfig {
    fn default() -> Self {
        SumoConfig {
            duration: 600.0,
            warmup: 60.0,
            dt: 0.5,
            sim_step: 0.25,
            trip_periods: vec![2.0],
            truck_share: 0.15,
            past: 4,
            future: 12,
            stride: 8,
            radius: 40.0,
            max_agents: 12,
            min_agents: 3,
            ego_spacing: 60.0,
        }
    }
}

/// Reads `trip_period = 2.0` (datasets made before several densities) and
/// `trip_periods = [1.0, 2.0]` alike.
fn one_or_more_periods<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<Vec<f64>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum OneOrMore {
        One(f64),
        More(Vec<f64>),
    }
    Ok(match OneOrMore::deserialize(d)? {
        OneOrMore::One(p) => vec![p],
        OneOrMore::More(v) => v,
    })
}

impl SumoConfig {
    /// The checks `generate` makes before simulating: at least one trip period, each a
    /// positive number of seconds, none twice.
    pub fn check_trip_periods(&self) -> std::result::Result<(), String> {
        if self.trip_periods.is_empty() {
            return Err("expected at least one trip period".into());
        }
        for (i, p) in self.trip_periods.iter().enumerate() {
            if !(p.is_finite() && *p > 0.0) {
                return Err(format!("expected positive seconds between trips, got {p}"));
            }
            if self.trip_periods[..i].contains(p) {
                return Err(format!("trip period {p} is listed twice (its scenes would repeat)"));
            }
        }
        Ok(())
    }

    /// The prefix of the scene ids of network `map` simulated at `trip_periods[density]`
    /// (see the module docs).
    pub fn scene_id_prefix(&self, map: &str, density: usize) -> String {
        if self.trip_periods.len() == 1 {
            map.to_string()
        } else {
            format!("{map}_tp{}", self.trip_periods[density].to_string().replace('.', "p"))
        }
    }
}

/// One simulation of a run: a network at one trip period. Units are numbered network-major
/// (`net * periods + density`); shards own units by that number.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct SimulationUnit {
    net: usize,
    density: usize,
}

fn simulation_units(nets: usize, periods: usize) -> Vec<SimulationUnit> {
    (0..nets)
        .flat_map(|net| (0..periods).map(move |density| SimulationUnit { net, density }))
        .collect()
}

/// Box sizes of the two vehicle types written into the SUMO type file.
pub const CAR_LW: (f64, f64) = (4.5, 1.8);
pub const TRUCK_LW: (f64, f64) = (8.5, 2.5);

fn sumo_home() -> PathBuf {
    std::env::var_os("SUMO_HOME")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("/usr/share/sumo"))
}

const INSTALL: &str = "install it with `sudo apt-get install sumo sumo-tools` (Debian/Ubuntu) or `pip install eclipse-sumo`";

/// Fail clearly when a SUMO tool is missing.
pub fn check_tool(name: &str) -> Result<()> {
    match Command::new(name).arg("--version").output() {
        Ok(o) if o.status.success() => Ok(()),
        _ => Err(Error::External(format!("{name}: SUMO tool not found on PATH; {INSTALL}"))),
    }
}

/// Networks bundled with SUMO, by short name.
pub fn bundled_nets() -> Vec<(&'static str, PathBuf)> {
    let h = sumo_home();
    let sc = h.join("tools/sumolib/scenario/scenarios");
    vec![
        ("acosta", sc.join("RealWorld/acosta/acosta_buslanes.net.xml")),
        ("pasubio", sc.join("RealWorld/pasubio/pasubio_buslanes.net.xml")),
        ("bologna-joined", sc.join("RealWorld/joined/joined_buslanes.net.xml")),
        ("rilsa", sc.join("RiLSA1/rilsa1.net.xml")),
        ("a10kw", h.join("tools/game/A10KW/osm.net.xml")),
        ("cross", h.join("tools/game/cross/cross.net.xml")),
        ("highway", h.join("tools/game/highway/highway.net.xml")),
        ("square", h.join("tools/game/square/square.net.xml")),
        ("grid6", h.join("tools/game/grid6/grid6.net.xml")),
    ]
}

/// Resolve a `--net` argument: a path, a bundled name (see [`bundled_nets`]) or
/// `netgenerate:grid|spider|rand` (generated into `work` with `seed`).
pub fn resolve_net(spec: &str, work: &Path, seed: u64) -> Result<PathBuf> {
    if let Some(kind) = spec.strip_prefix("netgenerate:") {
        check_tool("netgenerate")?;
        let out = work.join(format!("netgen_{kind}.net.xml"));
        let mut cmd = Command::new("netgenerate");
        match kind {
            "grid" => cmd.args([
                "--grid",
                "--grid.number",
                "4",
                "--grid.length",
                "150",
                "--default.lanenumber",
                "2",
            ]),
            "spider" => cmd.args([
                "--spider",
                "--spider.arm-number",
                "6",
                "--spider.circle-number",
                "3",
                "--spider.space-radius",
                "80",
            ]),
            "rand" => cmd.args([
                "--rand",
                "--rand.iterations",
                "60",
                "--rand.min-distance",
                "80",
                "--default.lanenumber",
                "2",
            ]),
            _ => {
                return Err(invalid(
                    spec,
                    "unknown generated network; expected netgenerate:grid, netgenerate:spider or netgenerate:rand",
                ));
            }
        };
        cmd.args([
            "--no-turnarounds",
            "true",
            "--default-junction-type",
            "traffic_light",
            "--seed",
            &seed.to_string(),
            "-o",
        ])
        .arg(&out);
        run(cmd, "netgenerate")?;
        return Ok(out);
    }
    let p = PathBuf::from(spec);
    if p.exists() {
        return Ok(p);
    }
    if let Some((_, p)) = bundled_nets().into_iter().find(|(n, _)| *n == spec) {
        if p.exists() {
            return Ok(p);
        }
        return Err(invalid(&p, format!("bundled network `{spec}` is missing; {INSTALL}")));
    }
    let names: Vec<&str> = bundled_nets().iter().map(|(n, _)| *n).collect();
    Err(invalid(
        spec,
        format!(
            "no such network file, and not a bundled name ({}) or netgenerate:grid|spider|rand",
            names.join(", ")
        ),
    ))
}

fn run(mut cmd: Command, what: &str) -> Result<()> {
    let o =
        cmd.output().map_err(|e| Error::External(format!("{what}: cannot run: {e}; {INSTALL}")))?;
    if !o.status.success() {
        let err = String::from_utf8_lossy(&o.stderr);
        let last = err
            .lines()
            .filter(|l| !l.trim().is_empty() && !l.contains("SUMO_HOME"))
            .take(3)
            .collect::<Vec<_>>()
            .join(" | ");
        return Err(Error::External(format!("{what}: failed ({}): {last}", o.status)));
    }
    Ok(())
}

/// One vehicle's FCD samples: frame index and `[x, y, heading, speed]` of the box centre.
#[derive(Clone, Debug)]
pub struct FcdTrack {
    pub class: VehicleClass,
    pub length: f64,
    pub width: f64,
    pub frames: Vec<(usize, [f64; 4])>,
}

/// Run SUMO on `net` (random trips departing every `trip_period` s on average, unless `routes`
/// is given) and return the FCD tracks, frames counted from the end of warm-up.
pub fn simulate(
    net: &Path,
    routes: Option<&Path>,
    work: &Path,
    cfg: &SumoConfig,
    trip_period: f64,
    seed: u64,
) -> Result<HashMap<String, FcdTrack>> {
    check_tool("sumo")?;
    std::fs::create_dir_all(work).map_err(|e| Error::io(work, "create directory", e))?;
    let types = work.join("types.add.xml");
    let p_truck = cfg.truck_share.clamp(0.0, 1.0);
    let types_xml = format!(
        "<additional>\n  <vTypeDistribution id=\"mix\">\n    <vType id=\"car\" vClass=\"passenger\" length=\"{}\" width=\"{}\" probability=\"{}\"/>\n    <vType id=\"truck\" vClass=\"truck\" length=\"{}\" width=\"{}\" probability=\"{}\"/>\n  </vTypeDistribution>\n</additional>\n",
        CAR_LW.0,
        CAR_LW.1,
        1.0 - p_truck,
        TRUCK_LW.0,
        TRUCK_LW.1,
        p_truck
    );
    std::fs::write(&types, types_xml).map_err(|e| Error::io(&types, "write", e))?;
    let end = cfg.warmup + cfg.duration;
    let routes = match routes {
        Some(r) => r.to_path_buf(),
        None => {
            let trips = work.join("trips.xml");
            let script = sumo_home().join("tools/randomTrips.py");
            if !script.exists() {
                return Err(invalid(&script, format!("randomTrips.py not found; {INSTALL}")));
            }
            let mut cmd = Command::new("python3");
            cmd.arg(&script).arg("-n").arg(net).arg("-o").arg(&trips);
            cmd.args([
                "-e",
                &format!("{end}"),
                "-p",
                &format!("{trip_period}"),
                "--seed",
                &seed.to_string(),
            ]);
            cmd.args([
                "--fringe-factor",
                "5",
                "--min-distance",
                "100",
                "--trip-attributes",
                "type=\"mix\"",
            ]);
            cmd.env("SUMO_HOME", sumo_home());
            run(cmd, "randomTrips.py")?;
            trips
        }
    };
    let fcd = work.join("fcd.xml");
    let mut cmd = Command::new("sumo");
    cmd.arg("-n")
        .arg(net)
        .arg("-r")
        .arg(&routes)
        .arg("-a")
        .arg(&types)
        .arg("--fcd-output")
        .arg(&fcd);
    cmd.args([
        "--step-length",
        &format!("{}", cfg.sim_step),
        "--device.fcd.period",
        &format!("{}", cfg.dt),
    ]);
    cmd.args([
        "--end",
        &format!("{end}"),
        "--seed",
        &seed.to_string(),
        "--no-step-log",
        "--no-warnings",
    ]);
    cmd.args(["--ignore-route-errors", "--xml-validation", "never", "--time-to-teleport", "120"]);
    cmd.env("SUMO_HOME", sumo_home());
    run(cmd, "sumo")?;
    parse_fcd(&fcd, cfg.dt, cfg.warmup)
}

/// Read a SUMO FCD file. Vehicle types `car*`/`truck*` map to the classes (anything else is
/// a car); the box centre is the front bumper moved back by half the length.
pub fn parse_fcd(path: &Path, dt: f64, warmup: f64) -> Result<HashMap<String, FcdTrack>> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| invalid(path, format!("cannot read FCD output: {e}")))?;
    let doc = roxmltree::Document::parse(&text)
        .map_err(|e| invalid(path, format!("not valid FCD XML: {e}")))?;
    let mut tracks: HashMap<String, FcdTrack> = HashMap::new();
    for ts in doc.root_element().children().filter(|n| n.has_tag_name("timestep")) {
        let time: f64 = ts
            .attribute("time")
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| invalid(path, "a <timestep> has no numeric `time`"))?;
        if time < warmup - 1e-6 {
            continue;
        }
        let frame = ((time - warmup) / dt).round() as usize;
        for v in ts.children().filter(|n| n.has_tag_name("vehicle")) {
            let id = v.attribute("id").unwrap_or("").to_string();
            let num = |k: &str| -> Result<f64> {
                v.attribute(k)
                    .and_then(|s| s.parse::<f64>().ok())
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| invalid(path, format!("vehicle `{id}` at t={time}: attribute `{k}` missing or not a number")))
            };
            let (x, y, angle, speed) = (num("x")?, num("y")?, num("angle")?, num("speed")?);
            let ty = v.attribute("type").unwrap_or("car");
            let (class, (l, w)) = if ty.starts_with("truck") {
                (VehicleClass::Truck, TRUCK_LW)
            } else {
                (VehicleClass::Car, CAR_LW)
            };
            let h = motionkit_geometry::wrap_angle((90.0 - angle).to_radians());
            let c = [x - 0.5 * l * h.cos(), y - 0.5 * l * h.sin()];
            tracks
                .entry(id)
                .or_insert_with(|| FcdTrack { class, length: l, width: w, frames: vec![] })
                .frames
                .push((frame, [c[0], c[1], h, speed]));
        }
    }
    Ok(tracks)
}

/// Which split a window starting at `start` (frames) of `total` belongs to, if wholly inside one.
fn split_of(start: usize, len: usize, total: usize) -> Option<&'static str> {
    let b1 = (total as f64 * 0.70) as usize;
    let b2 = (total as f64 * 0.85) as usize;
    let end = start + len;
    if end <= b1 {
        Some("train")
    } else if start >= b1 && end <= b2 {
        Some("val")
    } else if start >= b2 && end <= total {
        Some("test")
    } else {
        None
    }
}

/// Cut scenes from FCD tracks of one network. Returns (split, scene) pairs; scene ids are
/// `{id_prefix}_{start}_{vehicle}`.
pub fn cut_scenes(
    tracks: &HashMap<String, FcdTrack>,
    map: &str,
    id_prefix: &str,
    cfg: &SumoConfig,
    seed: u64,
) -> Vec<(&'static str, TrafficScene)> {
    let len = cfg.past + cfg.future;
    let total = tracks.values().flat_map(|t| t.frames.last().map(|f| f.0 + 1)).max().unwrap_or(0);
    let mut ids: Vec<&String> = tracks.keys().collect();
    ids.sort();
    // dense per-frame lookup
    let dense: Vec<(&String, &FcdTrack, usize, Vec<[f64; 4]>)> = ids
        .iter()
        .filter_map(|id| {
            let t = &tracks[*id];
            let first = t.frames.first()?.0;
            // keep the contiguous run from the first frame
            let mut states = vec![];
            for (k, (f, s)) in t.frames.iter().enumerate() {
                if *f != first + k {
                    break;
                }
                states.push(*s);
            }
            Some((*id, t, first, states))
        })
        .collect();
    let mut rng = Rng::new(seed);
    let mut out = vec![];
    let mut start = 0;
    while start + len <= total {
        let Some(split) = split_of(start, len, total) else {
            start += cfg.stride;
            continue;
        };
        let window = |i: usize| &dense[i].3[start - dense[i].2..start - dense[i].2 + len];
        // present over the whole window, and no teleport (SUMO moves stuck vehicles) or jump
        let present: Vec<usize> = (0..dense.len())
            .filter(|&i| dense[i].2 <= start && dense[i].2 + dense[i].3.len() >= start + len)
            .filter(|&i| {
                window(i).windows(2).all(|w| {
                    let d = (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
                    d <= w[0][3].max(w[1][3]) * cfg.dt * 1.5 + 1.0
                })
            })
            .collect();
        let mut egos: Vec<usize> =
            present.iter().copied().filter(|&i| window(i).iter().any(|s| s[3] > 2.0)).collect();
        rng.shuffle(&mut egos);
        let mut chosen: Vec<[f64; 2]> = vec![];
        for &e in &egos {
            let pe = window(e)[cfg.past - 1];
            if chosen.iter().any(|c| (c[0] - pe[0]).hypot(c[1] - pe[1]) < cfg.ego_spacing) {
                continue;
            }
            let mut near: Vec<(f64, usize)> = present
                .iter()
                .filter(|&&j| j != e)
                .map(|&j| {
                    let p = window(j)[cfg.past - 1];
                    ((p[0] - pe[0]).hypot(p[1] - pe[1]), j)
                })
                .filter(|(d, _)| *d <= cfg.radius)
                .collect();
            near.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            near.truncate(cfg.max_agents.saturating_sub(1));
            if near.len() + 1 < cfg.min_agents {
                continue;
            }
            chosen.push([pe[0], pe[1]]);
            let mk = |i: usize| {
                let (id, t, _, _) = &dense[i];
                Vehicle {
                    id: (*id).clone(),
                    class: t.class,
                    length: t.length,
                    width: t.width,
                    states: window(i)
                        .iter()
                        .map(|s| s.map(|v| (v * 1000.0).round() / 1000.0))
                        .collect(),
                }
            };
            let mut vehicles = vec![mk(e)];
            vehicles.extend(near.iter().map(|&(_, j)| mk(j)));
            out.push((
                split,
                TrafficScene {
                    id: format!("{id_prefix}_{start:05}_{}", dense[e].0),
                    map: map.to_string(),
                    dt: cfg.dt,
                    past: cfg.past,
                    future: cfg.future,
                    ego: 0,
                    vehicles,
                },
            ));
        }
        start += cfg.stride;
    }
    out
}

/// Summary of a generated dataset, written as `dataset.toml`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SumoDatasetInfo {
    pub generator: String,
    pub seed: u64,
    /// Every network of the run (a shard simulates those it owns).
    pub nets: Vec<String>,
    pub config: SumoConfig,
    /// Scenes written per split (by this shard, for a shard).
    pub scenes: BTreeMap<String, usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
}

/// The map name of each network of a run: its file name without `.net.xml`, made unique by
/// appending `_` in list order.
pub fn net_names(nets: &[String]) -> Vec<String> {
    let mut names: Vec<String> = vec![];
    for spec in nets {
        let mut name: String = spec
            .rsplit('/')
            .next()
            .unwrap_or(spec)
            .replace(".net.xml", "")
            .replace([':', '.'], "_");
        while names.contains(&name) {
            name.push('_');
        }
        names.push(name);
    }
    names
}

/// Make a whole dataset in `out`: for each network and trip period, simulate, cut and write;
/// or, for a shard, the simulation units (network `k`, period `j`, numbered
/// `k * periods + j`) whose number `u` has `u % N == I`. Network `k` is made (a generated one)
/// with seed `seed + 1000 k` and simulated at period `j` with seed `seed + 1000 k + j`, either
/// way, so every density of a network runs on the same roads. Refuses to overwrite an existing dataset, and a route file
/// with more than one trip period (the routes fix the traffic).
pub fn generate(
    nets: &[String],
    routes: Option<&Path>,
    out: &Path,
    cfg: &SumoConfig,
    seed: u64,
    shard: Shard,
    mut log: impl FnMut(&str),
) -> Result<SumoDatasetInfo> {
    if out.join("train.jsonl").exists() || out.join("dataset.toml").exists() {
        return Err(invalid(
            out,
            "already holds a dataset; choose another --out or remove it first (nothing was overwritten)",
        ));
    }
    cfg.check_trip_periods().map_err(|e| invalid(out, format!("trip periods: {e}")))?;
    if routes.is_some() && cfg.trip_periods.len() > 1 {
        return Err(invalid(
            out,
            "a route file fixes the traffic; give one trip period with --routes, not several",
        ));
    }
    let work = out.join(".sumo_work");
    let mut by_split: HashMap<&str, Vec<TrafficScene>> = HashMap::new();
    let names = net_names(nets);
    for dir in [out.join("maps"), work.clone()] {
        // `work` too: a generated network is written there before any simulation
        std::fs::create_dir_all(&dir)
            .map_err(|e| invalid(&dir, format!("cannot create directory: {e}")))?;
    }
    let units = simulation_units(nets.len(), cfg.trip_periods.len());
    let owned: Vec<SimulationUnit> =
        units.iter().enumerate().filter(|(u, _)| shard.owns(*u)).map(|(_, unit)| *unit).collect();
    for (k, (spec, name)) in nets.iter().zip(&names).enumerate() {
        let densities: Vec<usize> =
            owned.iter().filter(|unit| unit.net == k).map(|unit| unit.density).collect();
        if densities.is_empty() {
            continue;
        }
        // the network once, with its own seed: every density runs on the same roads (a
        // generated network differs by seed)
        let net_seed = seed.wrapping_add(k as u64 * 1000);
        let path = resolve_net(spec, &work, net_seed)?;
        let mut net = RoadNet::from_sumo_net(&path)?;
        net.name = name.clone();
        net.save(&out.join("maps").join(format!("{name}.json")))?;
        for density in densities {
            let s = net_seed.wrapping_add(density as u64);
            let period = cfg.trip_periods[density];
            let prefix = cfg.scene_id_prefix(name, density);
            let tracks = simulate(&path, routes, &work.join(&prefix), cfg, period, s)?;
            let scenes = cut_scenes(&tracks, name, &prefix, cfg, s);
            log(&format!(
                "{name} (a trip every {period} s): {} vehicles simulated, {} scenes",
                tracks.len(),
                scenes.len()
            ));
            for (split, sc) in scenes {
                by_split.entry(split).or_default().push(sc);
            }
        }
    }
    let mut counts = BTreeMap::new();
    for split in ["train", "val", "test"] {
        let v = by_split.remove(split).unwrap_or_default();
        counts.insert(split.to_string(), v.len());
        crate::traffic::write_scenes(&out.join(format!("{split}.jsonl")), &v)?;
    }
    let info = SumoDatasetInfo {
        generator: "motionkit strive data sumo (SUMO 1.15)".into(),
        seed,
        nets: nets.to_vec(),
        config: cfg.clone(),
        scenes: counts,
        shard: (!shard.is_whole()).then_some(shard),
    };
    let toml = toml::to_string(&info).map_err(|e| invalid(out, e.to_string()))?;
    motionkit_base::fs::write_atomic(&out.join("dataset.toml"), toml.as_bytes())?;
    std::fs::remove_dir_all(&work).ok();
    Ok(info)
}

/// What names a simulation unit's scenes: the `map` of their network and the start of their
/// `id`.
struct UnitKey {
    map: String,
    id_prefix: String,
}

impl UnitKey {
    fn of_units(units: &[SimulationUnit], names: &[String], cfg: &SumoConfig) -> Vec<UnitKey> {
        let key = |unit: &SimulationUnit| {
            let map = names[unit.net].clone();
            let id_prefix = format!("{}_", cfg.scene_id_prefix(&map, unit.density));
            UnitKey { map, id_prefix }
        };
        units.iter().map(key).collect()
    }
}

/// The index of the unit (in `keys`) a scene line of a run belongs to; `None` for a line of
/// no unit.
fn unit_of_scene_line(line: &str, keys: &[UnitKey]) -> Option<usize> {
    #[derive(Deserialize)]
    struct SceneKey {
        id: String,
        map: String,
    }
    let scene: SceneKey = serde_json::from_str(line).ok()?;
    keys.iter().position(|key| key.map == scene.map && scene.id.starts_with(&key.id_prefix))
}

/// Merge the shard directories of one `strive data sumo --shard I/N` run into `out`: the
/// dataset of the unsharded run, byte for byte (every simulation unit's scenes in unit order).
pub fn merge_shards(dirs: &[std::path::PathBuf], out: &Path) -> Result<SumoDatasetInfo> {
    let read = |d: &std::path::PathBuf| -> Result<SumoDatasetInfo> {
        let path = d.join("dataset.toml");
        let text = motionkit_base::fs::read_text(&path)?;
        toml::from_str(&text)
            .map_err(|e| invalid(&path, format!("not the dataset.toml of `strive data sumo`: {e}")))
    };
    let infos: Vec<SumoDatasetInfo> = dirs.iter().map(read).collect::<Result<_>>()?;
    let same =
        |i: &SumoDatasetInfo| SumoDatasetInfo { scenes: BTreeMap::new(), shard: None, ..i.clone() };
    let shards: Vec<Option<Shard>> = infos.iter().map(|i| i.shard).collect();
    let same_run: Vec<bool> = infos.iter().map(|i| same(i) == same(&infos[0])).collect();
    let owner = motionkit_base::shard::in_shard_order(dirs, &shards, &same_run, "dataset.toml")?;
    let count = owner.len();
    if out.join("dataset.toml").exists() || out.join("train.jsonl").exists() {
        return Err(invalid(out, "already holds a dataset; choose another --out"));
    }
    let names = net_names(&infos[0].nets);
    let cfg = &infos[0].config;
    let units = simulation_units(names.len(), cfg.trip_periods.len());
    let owner_of = |u: usize| owner[u % count];
    let keys = UnitKey::of_units(&units, &names, cfg);
    let mut counts = BTreeMap::new();
    for split in ["train", "val", "test"] {
        let texts: Vec<String> = dirs
            .iter()
            .map(|d| motionkit_base::fs::read_text(&d.join(format!("{split}.jsonl"))))
            .collect::<Result<_>>()?;
        // each line is parsed once and filed under its simulation, if its shard owns that one
        let mut by_unit: Vec<Vec<&str>> = vec![Vec::new(); units.len()];
        for (shard, text) in texts.iter().enumerate() {
            for line in text.lines() {
                let unit = unit_of_scene_line(line, &keys);
                if let Some(u) = unit.filter(|&u| owner_of(u) == shard) {
                    by_unit[u].push(line);
                }
            }
        }
        let n: usize = by_unit.iter().map(Vec::len).sum();
        let mut merged = String::new();
        for line in by_unit.iter().flatten() {
            merged.push_str(line);
            merged.push('\n');
        }
        let expected: usize = infos.iter().map(|i| i.scenes.get(split).copied().unwrap_or(0)).sum();
        if n != expected {
            return Err(invalid(
                out,
                format!(
                    "the shards list {expected} {split} scenes but hold {n} of the run's networks"
                ),
            ));
        }
        counts.insert(split.to_string(), n);
        motionkit_base::fs::write_atomic(&out.join(format!("{split}.jsonl")), merged.as_bytes())?;
    }
    for (u, unit) in units.iter().enumerate().filter(|(_, unit)| unit.density == 0) {
        let file = format!("{}.json", names[unit.net]);
        let from = dirs[owner_of(u)].join("maps").join(&file);
        let bytes =
            std::fs::read(&from).map_err(|e| invalid(&from, format!("cannot read: {e}")))?;
        motionkit_base::fs::write_atomic(&out.join("maps").join(&file), &bytes)?;
    }
    let info = SumoDatasetInfo { scenes: counts, shard: None, ..infos[0].clone() };
    let toml = toml::to_string(&info).map_err(|e| invalid(out, e.to_string()))?;
    motionkit_base::fs::write_atomic(&out.join("dataset.toml"), toml.as_bytes())?;
    Ok(info)
}

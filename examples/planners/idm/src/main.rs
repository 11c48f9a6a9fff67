//! An external planner for `motionkit strive attack --planner exec:...`, written in Rust.
//!
//! It speaks motionkit's planner protocol, version 1 (the crate docs of motionkit-strive, module
//! `planner::exec`): one JSON object per line on stdin, one answer per line on stdout, flushed
//! after every line. It depends on nothing of motionkit, only on a JSON parser.
//!
//! Behaviour: follow the centreline of the car lane nearest the ego (taking the straightest
//! successor at forks) and drive it with the Intelligent Driver Model (Treiber et al. 2000):
//! `a = a_max (1 - (v / v0)^4 - (s* / s)^2)` with `s* = s0 + v T + v dv / (2 sqrt(a_max b))`,
//! towards the lane's speed limit `v0`, behind the nearest vehicle ahead in the lane.
//!
//! Build and run: `cargo build --release -p motionkit-example-idm-planner`, then
//! `motionkit strive attack --planner exec:target/release/idm-planner --out out/idm`.

use std::io::{BufRead, Write};

use serde_json::{Value, json};

/// IDM parameters: maximum acceleration and comfortable braking (m/s^2), time headway (s),
/// standstill gap (m), and the hardest braking the car can do (m/s^2).
const A_MAX: f64 = 1.5;
const B_COMFORT: f64 = 2.0;
const HEADWAY: f64 = 1.5;
const S0: f64 = 2.0;
const B_MAX: f64 = 8.0;
/// How far (m) from the path's centreline another vehicle counts as in the lane.
const IN_LANE: f64 = 2.0;
/// The heading points at the path this far (m) ahead, turning at most `YAW_MAX` (rad/s).
const LOOK_AHEAD: f64 = 4.0;
const YAW_MAX: f64 = 1.2;

type P2 = [f64; 2];

fn wrap(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI) - std::f64::consts::PI
}

/// A polyline with cumulative arc lengths.
struct Path {
    points: Vec<P2>,
    arc: Vec<f64>,
    /// Speed limit (m/s) from each point on.
    limit: Vec<f64>,
}

impl Path {
    fn new(points: Vec<P2>, limit: Vec<f64>) -> Path {
        let mut arc = vec![0.0];
        for w in points.windows(2) {
            let last = arc[arc.len() - 1];
            arc.push(last + (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]));
        }
        Path { points, arc, limit }
    }

    /// Arc length of the closest point to `p`, and the distance to it.
    fn project(&self, p: P2) -> (f64, f64) {
        let mut best = (0.0, f64::INFINITY);
        for (i, w) in self.points.windows(2).enumerate() {
            let (d, len) = ([w[1][0] - w[0][0], w[1][1] - w[0][1]], self.arc[i + 1] - self.arc[i]);
            if len < 1e-9 {
                continue;
            }
            let t =
                (((p[0] - w[0][0]) * d[0] + (p[1] - w[0][1]) * d[1]) / (len * len)).clamp(0.0, 1.0);
            let q = [w[0][0] + t * d[0], w[0][1] + t * d[1]];
            let dist = (p[0] - q[0]).hypot(p[1] - q[1]);
            if dist < best.1 {
                best = (self.arc[i] + t * len, dist);
            }
        }
        best
    }

    /// Point, heading and speed limit at arc length `s` (clamped to the path).
    fn at(&self, s: f64) -> (P2, f64, f64) {
        let last = self.points.len() - 2;
        let i = self.arc.partition_point(|&a| a <= s).saturating_sub(1).min(last);
        let (a, b) = (self.points[i], self.points[i + 1]);
        let len = (self.arc[i + 1] - self.arc[i]).max(1e-9);
        let t = ((s - self.arc[i]) / len).clamp(0.0, 1.0);
        let heading = (b[1] - a[1]).atan2(b[0] - a[0]);
        ([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])], heading, self.limit[i])
    }
}

fn point(v: &Value) -> P2 {
    [v[0].as_f64().unwrap_or(0.0), v[1].as_f64().unwrap_or(0.0)]
}

fn shape(lane: &Value) -> Vec<P2> {
    lane["shape"].as_array().map(|a| a.iter().map(point).collect()).unwrap_or_default()
}

/// The path along the car lane nearest to the ego pose (heading within 30 degrees), about
/// 300 m long; straight ahead if there is none.
fn lane_path(lanes: &[Value], x: f64, y: f64, h: f64) -> Path {
    let straight =
        || Path::new(vec![[x, y], [x + 300.0 * h.cos(), y + 300.0 * h.sin()]], vec![13.9; 2]);
    let is_car =
        |i: usize| lanes[i]["cars"].as_bool().unwrap_or(false) && shape(&lanes[i]).len() >= 2;
    let mut start = None;
    let mut best = 3.0;
    for i in (0..lanes.len()).filter(|&i| is_car(i)) {
        let p = Path::new(shape(&lanes[i]), vec![0.0; shape(&lanes[i]).len()]);
        let (s, d) = p.project([x, y]);
        if d < best && wrap(p.at(s).1 - h).abs() < 30f64.to_radians() {
            (best, start) = (d, Some(i));
        }
    }
    let Some(mut lane) = start else { return straight() };
    let (mut points, mut limit) = (Vec::<P2>::new(), Vec::new());
    let mut length = 0.0;
    while length < 300.0 && points.len() < 5000 {
        let sh = shape(&lanes[lane]);
        let speed = lanes[lane]["speed"].as_f64().unwrap_or(13.9);
        for p in &sh {
            if points.last().is_none_or(|q: &P2| (p[0] - q[0]).hypot(p[1] - q[1]) > 0.05) {
                if let Some(q) = points.last() {
                    length += (p[0] - q[0]).hypot(p[1] - q[1]);
                }
                points.push(*p);
                limit.push(speed);
            }
        }
        let n = sh.len();
        let end = (sh[n - 1][1] - sh[n - 2][1]).atan2(sh[n - 1][0] - sh[n - 2][0]);
        let turn = |j: usize| {
            let s = shape(&lanes[j]);
            wrap((s[1][1] - s[0][1]).atan2(s[1][0] - s[0][0]) - end).abs()
        };
        let succ = lanes[lane]["succ"].as_array().cloned().unwrap_or_default();
        let next = succ
            .iter()
            .filter_map(|j| j.as_u64().map(|j| j as usize))
            .filter(|&j| j < lanes.len() && is_car(j))
            .min_by(|&a, &b| turn(a).total_cmp(&turn(b)));
        match next {
            Some(j) => lane = j,
            None => break,
        }
    }
    if points.len() < 2 { straight() } else { Path::new(points, limit) }
}

struct Planner {
    map_file: String,
    lanes: Vec<Value>,
    path: Option<Path>,
    /// The ego's arc length along the path and its length (m).
    s: f64,
    length: f64,
}

impl Planner {
    fn reset(&mut self, msg: &Value) -> Result<(), String> {
        let map = msg["map"].as_str().ok_or("reset without a map")?;
        if map != self.map_file {
            let text = std::fs::read_to_string(map).map_err(|e| format!("{map}: {e}"))?;
            let net: Value = serde_json::from_str(&text).map_err(|e| format!("{map}: {e}"))?;
            self.lanes = net["lanes"].as_array().cloned().ok_or(format!("{map}: no lanes"))?;
            self.map_file = map.to_string();
        }
        self.length = msg["ego"]["length"].as_f64().unwrap_or(4.5);
        let past = msg["ego"]["past"].as_array().ok_or("reset without ego.past")?;
        let now = past.last().ok_or("empty ego.past")?;
        let (x, y, h) = (
            now[0].as_f64().unwrap_or(0.0),
            now[1].as_f64().unwrap_or(0.0),
            now[2].as_f64().unwrap_or(0.0),
        );
        let path = lane_path(&self.lanes, x, y, h);
        self.s = path.project([x, y]).0;
        self.path = Some(path);
        Ok(())
    }

    /// The ego state `dt` later.
    fn step(&mut self, msg: &Value, dt: f64) -> Result<[f64; 4], String> {
        let path = self.path.as_ref().ok_or("step before reset")?;
        let v = msg["ego"][3].as_f64().ok_or("step without ego speed")?;
        // the nearest vehicle ahead in the lane: gap (m) and its speed
        let mut leader: Option<(f64, f64)> = None;
        for a in msg["agents"].as_array().into_iter().flatten() {
            let Some(now) = a["history"].as_array().and_then(|h| h.last()) else { continue };
            let (s, d) = path.project(point(now));
            let gap = s - self.s - 0.5 * (self.length + a["length"].as_f64().unwrap_or(4.5));
            if d < IN_LANE && s > self.s && leader.is_none_or(|l| gap < l.0) {
                leader = Some((gap, now[3].as_f64().unwrap_or(0.0)));
            }
        }
        let v0 = path.at(self.s).2.max(1.0);
        let mut accel = A_MAX * (1.0 - (v / v0).powi(4));
        if let Some((gap, v_lead)) = leader {
            let wanted = S0 + v * HEADWAY + v * (v - v_lead) / (2.0 * (A_MAX * B_COMFORT).sqrt());
            accel -= A_MAX * (wanted.max(0.0) / gap.max(0.1)).powi(2);
        }
        let v_next = (v + accel.max(-B_MAX) * dt).max(0.0);
        self.s += 0.5 * (v + v_next) * dt;
        let (p, _, _) = path.at(self.s);
        // heading towards a point a little ahead, so that the corners of the lane polylines
        // are rounded, turning at most YAW_MAX
        let (ahead, _, _) = path.at(self.s + LOOK_AHEAD);
        let toward = (ahead[1] - p[1]).atan2(ahead[0] - p[0]);
        let h = msg["ego"][2].as_f64().unwrap_or(toward);
        let heading = wrap(h + wrap(toward - h).clamp(-YAW_MAX * dt, YAW_MAX * dt));
        Ok([p[0], p[1], heading, v_next])
    }
}

fn main() {
    let mut planner =
        Planner { map_file: String::new(), lanes: vec![], path: None, s: 0.0, length: 4.5 };
    let mut dt = 0.2;
    let stdout = std::io::stdout();
    for line in std::io::stdin().lock().lines() {
        let Ok(line) = line else { break };
        if line.trim().is_empty() {
            continue;
        }
        let msg: Value = match serde_json::from_str(&line) {
            Ok(m) => m,
            Err(e) => {
                eprintln!("idm-planner: not JSON ({e}): {line}");
                std::process::exit(2);
            }
        };
        let answer = match msg["type"].as_str() {
            Some("reset") => {
                dt = msg["dt"].as_f64().unwrap_or(0.2);
                planner.reset(&msg).map(|()| json!({"type": "ready"}))
            }
            Some("step") => planner.step(&msg, dt).map(|s| json!({"state": s})),
            Some("end") => continue,
            other => Err(format!("unknown message type {other:?}")),
        };
        match answer {
            Ok(a) => {
                let mut out = stdout.lock();
                // one line per answer, flushed, or motionkit waits for it until its timeout
                if writeln!(out, "{a}").and_then(|()| out.flush()).is_err() {
                    break;
                }
            }
            Err(e) => {
                eprintln!("idm-planner: {e}");
                std::process::exit(1);
            }
        }
    }
}

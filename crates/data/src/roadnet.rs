//! Road networks: lanes, the lane graph and the rasterized map layers of a traffic scene.
//!
//! A [`RoadNet`] is read from a SUMO `.net.xml` file ([`RoadNet::from_sumo_net`]) and stored
//! as JSON (`maps/NAME.json` in a traffic dataset, see [`crate::traffic`]):
//! ```text
//! { "name": str, "lanes": [ { "id": str, "edge": str, "index": int, "internal": bool,
//!       "width": m, "speed": m/s, "cars": bool, "shape": [[x, y], ...], "succ": [lane index] } ],
//!   "edges": [ { "id": str, "from": node, "to": node, "internal": bool, "lanes": [lane index] } ],
//!   "junctions": [ [[x, y], ...] ] }
//! ```
//! Coordinates are SUMO's network coordinates in metres (+y up). `cars` says whether a
//! passenger car may use the lane (the planner's lane graph); every lane open to some road
//! vehicle (cars, trucks, buses, ...) is drivable surface. `succ` are lane indices reachable
//! by driving on: a normal lane's successors are the junction-internal lanes of its
//! connections (or the next lane directly), an internal lane's successor is the lane it leads
//! into.
//!
//! [`MapRaster`] rasterizes the three map layers of the thesis available from a network:
//! drivable area (lanes and junctions), lane dividers (between adjacent same-direction lanes)
//! and road dividers (the left border of an edge whose opposite-direction edge exists). The
//! carpark layer of nuScenes has no counterpart in SUMO networks and is left out.

use std::collections::HashMap;
use std::path::Path;

use motionkit_geometry::{Grid, P2, Polygon, Se2};
use serde::{Deserialize, Serialize};

use crate::{Result, invalid};

/// One lane: a centreline polyline with a width.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Lane {
    pub id: String,
    pub edge: String,
    pub index: usize,
    pub internal: bool,
    pub width: f64,
    pub speed: f64,
    pub cars: bool,
    pub shape: Vec<P2>,
    pub succ: Vec<usize>,
}

/// A directed edge (road segment) made of lanes, index 0 rightmost.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Edge {
    pub id: String,
    pub from: String,
    pub to: String,
    pub internal: bool,
    pub lanes: Vec<usize>,
}

/// A road network with its lane graph.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RoadNet {
    pub name: String,
    pub lanes: Vec<Lane>,
    pub edges: Vec<Edge>,
    pub junctions: Vec<Vec<P2>>,
}

/// The closest point of a polyline to a query point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Projection {
    /// Arc length along the polyline (m).
    pub s: f64,
    /// Distance from the query to the polyline (m).
    pub dist: f64,
    /// Tangent heading at the closest point (rad).
    pub heading: f64,
    pub point: P2,
}

/// Cumulative arc lengths of a polyline (first 0).
pub fn arc_lengths(pts: &[P2]) -> Vec<f64> {
    let mut out = Vec::with_capacity(pts.len());
    let mut acc = 0.0;
    for (i, p) in pts.iter().enumerate() {
        if i > 0 {
            acc += dist(*p, pts[i - 1]);
        }
        out.push(acc);
    }
    out
}

fn dist(a: P2, b: P2) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Project `p` onto the polyline `pts` (at least two points).
pub fn project(pts: &[P2], p: P2) -> Projection {
    let mut best = Projection { s: 0.0, dist: f64::INFINITY, heading: 0.0, point: pts[0] };
    let mut acc = 0.0;
    for w in pts.windows(2) {
        let (a, b) = (w[0], w[1]);
        let d = [b[0] - a[0], b[1] - a[1]];
        let len2 = d[0] * d[0] + d[1] * d[1];
        let len = len2.sqrt();
        if len < 1e-9 {
            continue;
        }
        let t = (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / len2).clamp(0.0, 1.0);
        let q = [a[0] + t * d[0], a[1] + t * d[1]];
        let e = dist(p, q);
        if e < best.dist {
            best = Projection { s: acc + t * len, dist: e, heading: d[1].atan2(d[0]), point: q };
        }
        acc += len;
    }
    best
}

/// Point and heading at arc length `s` (clamped; extrapolated linearly past the end).
pub fn point_at(pts: &[P2], cum: &[f64], s: f64) -> (P2, f64) {
    let n = pts.len();
    if n == 1 {
        return (pts[0], 0.0);
    }
    let mut i = match cum.binary_search_by(|v| v.total_cmp(&s)) {
        Ok(i) => i,
        Err(i) => i,
    };
    i = i.clamp(1, n - 1);
    let (a, b) = (pts[i - 1], pts[i]);
    let len = (cum[i] - cum[i - 1]).max(1e-9);
    let t = (s - cum[i - 1]) / len;
    let t = if i == 1 { t.max(0.0) } else { t };
    let t = if i == n - 1 { t } else { t.min(1.0) };
    ([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])], (b[1] - a[1]).atan2(b[0] - a[0]))
}

/// Resample a polyline every `step` metres (keeps both ends).
pub fn resample(pts: &[P2], step: f64) -> Vec<P2> {
    let cum = arc_lengths(pts);
    let total = *cum.last().unwrap_or(&0.0);
    let n = (total / step).ceil().max(1.0) as usize;
    (0..=n).map(|i| point_at(pts, &cum, total * i as f64 / n as f64).0).collect()
}

/// Offset a polyline sideways by `d` (positive = left of the driving direction).
pub fn offset(pts: &[P2], d: f64) -> Vec<P2> {
    let n = pts.len();
    (0..n)
        .map(|i| {
            let a = pts[i.saturating_sub(1)];
            let b = pts[(i + 1).min(n - 1)];
            let t = [b[0] - a[0], b[1] - a[1]];
            let l = (t[0] * t[0] + t[1] * t[1]).sqrt().max(1e-9);
            [pts[i][0] - d * t[1] / l, pts[i][1] + d * t[0] / l]
        })
        .collect()
}

fn parse_shape(s: &str, path: &Path, what: &str) -> Result<Vec<P2>> {
    let mut out = Vec::new();
    for tok in s.split_whitespace() {
        let mut it = tok.split(',');
        let x = it.next().and_then(|v| v.parse::<f64>().ok());
        let y = it.next().and_then(|v| v.parse::<f64>().ok());
        match (x, y) {
            (Some(x), Some(y)) if x.is_finite() && y.is_finite() => out.push([x, y]),
            _ => {
                return Err(invalid(path, format!("{what}: shape point `{tok}` is not `x,y`")));
            }
        }
    }
    Ok(out)
}

/// Vehicle classes that make a lane drivable surface.
const ROAD_CLASSES: [&str; 12] = [
    "passenger",
    "private",
    "taxi",
    "bus",
    "coach",
    "delivery",
    "truck",
    "trailer",
    "emergency",
    "authority",
    "evehicle",
    "custom1",
];

fn allows(allow: Option<&str>, disallow: Option<&str>, class: &str) -> bool {
    if let Some(a) = allow {
        let a: Vec<&str> = a.split_whitespace().collect();
        return a.contains(&"all") || a.contains(&class);
    }
    if let Some(d) = disallow {
        let d: Vec<&str> = d.split_whitespace().collect();
        return !(d.contains(&"all") || d.contains(&class));
    }
    true
}

impl RoadNet {
    /// Read a SUMO network (`.net.xml`). Lanes open to no road vehicle (sidewalks, bike paths,
    /// rails) are dropped.
    pub fn from_sumo_net(path: &Path) -> Result<RoadNet> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| invalid(path, format!("cannot read network file: {e}")))?;
        let doc = roxmltree::Document::parse(&text)
            .map_err(|e| invalid(path, format!("not a valid XML network file: {e}")))?;
        let root = doc.root_element();
        if root.tag_name().name() != "net" {
            return Err(invalid(
                path,
                format!("root element is <{}>, expected a SUMO <net>", root.tag_name().name()),
            ));
        }
        let name = path
            .file_name()
            .map(|n| {
                n.to_string_lossy().trim_end_matches(".xml").trim_end_matches(".net").to_string()
            })
            .unwrap_or_else(|| "net".into());
        let mut net = RoadNet { name, lanes: vec![], edges: vec![], junctions: vec![] };
        let mut lane_ix: HashMap<String, usize> = HashMap::new();
        let mut edge_ix: HashMap<String, usize> = HashMap::new();
        for node in root.children().filter(|n| n.is_element()) {
            match node.tag_name().name() {
                "edge" => {
                    let id = node
                        .attribute("id")
                        .ok_or_else(|| invalid(path, "an <edge> has no `id` attribute"))?
                        .to_string();
                    let function = node.attribute("function").unwrap_or("normal");
                    if !matches!(function, "normal" | "internal") {
                        continue; // walkingarea, crossing, connector
                    }
                    let internal = function == "internal";
                    let mut edge = Edge {
                        id: id.clone(),
                        from: node.attribute("from").unwrap_or("").to_string(),
                        to: node.attribute("to").unwrap_or("").to_string(),
                        internal,
                        lanes: vec![],
                    };
                    for ln in node.children().filter(|n| n.has_tag_name("lane")) {
                        let lid = ln.attribute("id").ok_or_else(|| {
                            invalid(path, format!("edge `{id}`: a <lane> has no `id`"))
                        })?;
                        let what = format!("lane `{lid}`");
                        let (allow, disallow) = (ln.attribute("allow"), ln.attribute("disallow"));
                        if !ROAD_CLASSES.iter().any(|c| allows(allow, disallow, c)) {
                            continue;
                        }
                        let shape = parse_shape(
                            ln.attribute("shape").ok_or_else(|| {
                                invalid(path, format!("{what}: no `shape` attribute"))
                            })?,
                            path,
                            &what,
                        )?;
                        if shape.len() < 2 {
                            return Err(invalid(
                                path,
                                format!("{what}: `shape` needs at least two points"),
                            ));
                        }
                        let num = |k: &str, default: f64| -> Result<f64> {
                            match ln.attribute(k) {
                                None => Ok(default),
                                Some(v) => v
                                    .parse::<f64>()
                                    .ok()
                                    .filter(|v| v.is_finite() && *v > 0.0)
                                    .ok_or_else(|| {
                                        invalid(
                                            path,
                                            format!(
                                                "{what}: `{k}`=\"{v}\" is not a positive number"
                                            ),
                                        )
                                    }),
                            }
                        };
                        let lane = Lane {
                            id: lid.to_string(),
                            edge: id.clone(),
                            index: ln
                                .attribute("index")
                                .and_then(|v| v.parse().ok())
                                .unwrap_or(edge.lanes.len()),
                            internal,
                            width: num("width", 3.2)?,
                            speed: num("speed", 13.89)?,
                            cars: allows(allow, disallow, "passenger"),
                            shape,
                            succ: vec![],
                        };
                        lane_ix.insert(lane.id.clone(), net.lanes.len());
                        edge.lanes.push(net.lanes.len());
                        net.lanes.push(lane);
                    }
                    if !edge.lanes.is_empty() {
                        edge_ix.insert(id, net.edges.len());
                        net.edges.push(edge);
                    }
                }
                "junction" => {
                    if node.attribute("type") == Some("internal") {
                        continue;
                    }
                    if let Some(s) = node.attribute("shape") {
                        let what = format!("junction `{}`", node.attribute("id").unwrap_or("?"));
                        let poly = parse_shape(s, path, &what)?;
                        if poly.len() >= 3 {
                            net.junctions.push(poly);
                        }
                    }
                }
                "connection" => {
                    let (Some(from), Some(to), Some(fl), Some(tl)) = (
                        node.attribute("from"),
                        node.attribute("to"),
                        node.attribute("fromLane"),
                        node.attribute("toLane"),
                    ) else {
                        continue;
                    };
                    let a = lane_ix.get(&format!("{from}_{fl}")).copied();
                    let b = lane_ix.get(&format!("{to}_{tl}")).copied();
                    let via = node.attribute("via").and_then(|v| lane_ix.get(v).copied());
                    match (a, via, b) {
                        (Some(a), Some(v), _) => push_unique(&mut net.lanes[a].succ, v),
                        (Some(a), None, Some(b)) => push_unique(&mut net.lanes[a].succ, b),
                        _ => {}
                    }
                    if let (Some(v), Some(b)) = (via, b)
                        && net.lanes[v].internal
                    {
                        // an internal lane leads into the target lane (a via chain ends there)
                        if !net.lanes[v].succ.iter().any(|&s| net.lanes[s].internal) {
                            push_unique(&mut net.lanes[v].succ, b);
                        }
                    }
                }
                _ => {}
            }
        }
        if net.lanes.is_empty() {
            return Err(invalid(path, "the network has no lane open to road vehicles"));
        }
        // internal lanes split in two (`:j_0_0` -> `:j_4_0`) are chained by a connection whose
        // `from` is the internal edge; those were handled above as ordinary connections.
        Ok(net)
    }

    /// Axis-aligned bounds of all lanes and junctions.
    pub fn bounds(&self) -> (P2, P2) {
        let mut lo = [f64::INFINITY; 2];
        let mut hi = [f64::NEG_INFINITY; 2];
        let pts =
            self.lanes.iter().flat_map(|l| l.shape.iter()).chain(self.junctions.iter().flatten());
        for p in pts {
            for k in 0..2 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        (lo, hi)
    }

    /// Lanes a vehicle at `pose` may be driving on: centreline within `max_dist` metres and
    /// tangent heading within `max_angle` radians, sorted by distance. Car lanes only.
    pub fn match_lanes(
        &self,
        pose: Se2,
        max_dist: f64,
        max_angle: f64,
    ) -> Vec<(usize, Projection)> {
        let mut out: Vec<(usize, Projection)> = self
            .lanes
            .iter()
            .enumerate()
            .filter(|(_, l)| l.cars)
            .filter_map(|(i, l)| {
                let pr = project(&l.shape, [pose.x, pose.y]);
                let dh = motionkit_geometry::wrap_angle(pr.heading - pose.theta).abs();
                (pr.dist <= max_dist && dh <= max_angle).then_some((i, pr))
            })
            .collect();
        out.sort_by(|a, b| a.1.dist.total_cmp(&b.1.dist));
        out
    }

    /// Follow the lane graph from `lane` for at least `length` metres, at each fork taking the
    /// successor whose start heading turns least (deterministic). Returns the lane sequence.
    pub fn straightest_path(&self, lane: usize, length: f64) -> Vec<usize> {
        let mut path = vec![lane];
        let mut total = arc_lengths(&self.lanes[lane].shape).last().copied().unwrap_or(0.0);
        while total < length && path.len() < 64 {
            let cur = &self.lanes[*path.last().unwrap()];
            let end_h = end_heading(&cur.shape);
            let next = cur.succ.iter().copied().filter(|&s| self.lanes[s].cars).min_by(|&a, &b| {
                let da =
                    motionkit_geometry::wrap_angle(start_heading(&self.lanes[a].shape) - end_h)
                        .abs();
                let db =
                    motionkit_geometry::wrap_angle(start_heading(&self.lanes[b].shape) - end_h)
                        .abs();
                da.total_cmp(&db).then(a.cmp(&b))
            });
            let Some(n) = next else { break };
            total += arc_lengths(&self.lanes[n].shape).last().copied().unwrap_or(0.0);
            path.push(n);
        }
        path
    }

    /// The concatenated centreline of a lane sequence (duplicate joints removed).
    pub fn path_polyline(&self, lanes: &[usize]) -> Vec<P2> {
        let mut pts: Vec<P2> = Vec::new();
        for &l in lanes {
            for &p in &self.lanes[l].shape {
                if pts.last().is_none_or(|q| dist(*q, p) > 0.05) {
                    pts.push(p);
                }
            }
        }
        pts
    }

    /// Check invariants of a network loaded from JSON.
    pub fn validate(&self, path: &Path) -> Result<()> {
        for (i, l) in self.lanes.iter().enumerate() {
            if l.shape.len() < 2 {
                return Err(invalid(
                    path,
                    format!("lanes[{i}] (`{}`): `shape` needs at least two points", l.id),
                ));
            }
            if !(l.width.is_finite() && l.width > 0.0) {
                return Err(invalid(
                    path,
                    format!("lanes[{i}] (`{}`): `width` must be positive", l.id),
                ));
            }
            if let Some(&s) = l.succ.iter().find(|&&s| s >= self.lanes.len()) {
                return Err(invalid(
                    path,
                    format!(
                        "lanes[{i}]: `succ` refers to lane {s}, but there are {}",
                        self.lanes.len()
                    ),
                ));
            }
            if l.shape.iter().flatten().any(|v| !v.is_finite()) {
                return Err(invalid(
                    path,
                    format!("lanes[{i}]: `shape` has a non-finite coordinate"),
                ));
            }
        }
        for (i, e) in self.edges.iter().enumerate() {
            if let Some(&l) = e.lanes.iter().find(|&&l| l >= self.lanes.len()) {
                return Err(invalid(
                    path,
                    format!(
                        "edges[{i}]: `lanes` refers to lane {l}, but there are {}",
                        self.lanes.len()
                    ),
                ));
            }
        }
        Ok(())
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let bytes = serde_json::to_vec(self).map_err(|e| invalid(path, e.to_string()))?;
        motionkit_base::fs::write_atomic(path, &bytes)?;
        Ok(())
    }

    pub fn load(path: &Path) -> Result<RoadNet> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| invalid(path, format!("cannot read map: {e}")))?;
        let net: RoadNet = serde_json::from_str(&text)
            .map_err(|e| invalid(path, format!("not a motionkit road network JSON: {e}")))?;
        net.validate(path)?;
        Ok(net)
    }
}

fn push_unique(v: &mut Vec<usize>, x: usize) {
    if !v.contains(&x) {
        v.push(x);
    }
}

fn start_heading(p: &[P2]) -> f64 {
    (p[1][1] - p[0][1]).atan2(p[1][0] - p[0][0])
}

fn end_heading(p: &[P2]) -> f64 {
    let n = p.len();
    (p[n - 1][1] - p[n - 2][1]).atan2(p[n - 1][0] - p[n - 2][0])
}

/// Bit of [`MapRaster::data`] per layer.
pub const DRIVABLE: u8 = 1;
pub const LANE_DIVIDER: u8 = 2;
pub const ROAD_DIVIDER: u8 = 4;
/// Layers in channel order of [`MapRaster::crop`].
pub const LAYERS: [u8; 3] = [DRIVABLE, LANE_DIVIDER, ROAD_DIVIDER];

/// The map layers of a network rasterized on one grid, one bit per layer per pixel.
#[derive(Clone, Debug)]
pub struct MapRaster {
    pub grid: Grid,
    pub data: Vec<u8>,
}

/// The map layers at a point, read bilinearly ([`MapRaster::bilinear`]).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BilinearRead {
    pub value: [f32; LAYERS.len()],
    /// `[d/dx, d/dy]` of each layer's value (per metre).
    pub gradient: [[f32; 2]; LAYERS.len()],
}

/// The local points of a heading-aligned `rows x cols` patch spanning `x` (forward) in
/// `[x0, x1]` and `y` (left) in `[y0, y1]`, ends included, row-major; row 0 is the far front
/// (`x1`), column 0 the far left (`y1`), as in [`MapRaster::crop`]. One row or column sits
/// at the middle.
pub fn patch_points(extent: [f64; 4], rows: usize, cols: usize) -> Vec<P2> {
    let [x0, x1, y0, y1] = extent;
    let at = |lo: f64, hi: f64, k: usize, i: usize| {
        if k == 1 { (lo + hi) / 2.0 } else { hi - i as f64 * (hi - lo) / (k - 1) as f64 }
    };
    let mut points = Vec::with_capacity(rows * cols);
    for r in 0..rows {
        for c in 0..cols {
            points.push([at(x0, x1, rows, r), at(y0, y1, cols, c)]);
        }
    }
    points
}

/// Width of a painted divider line (m).
const DIVIDER_WIDTH: f64 = 0.5;

fn stroke(r: &mut MapRaster, pts: &[P2], half: f64, bit: u8, caps: bool) {
    for w in pts.windows(2) {
        let (a, b) = (w[0], w[1]);
        let d = [b[0] - a[0], b[1] - a[1]];
        let l = (d[0] * d[0] + d[1] * d[1]).sqrt();
        if l < 1e-6 {
            continue;
        }
        let n = [-d[1] / l * half, d[0] / l * half];
        let quad = Polygon::new(vec![
            [a[0] + n[0], a[1] + n[1]],
            [a[0] - n[0], a[1] - n[1]],
            [b[0] - n[0], b[1] - n[1]],
            [b[0] + n[0], b[1] + n[1]],
        ]);
        r.fill(&quad, bit);
    }
    if caps {
        for p in pts {
            r.fill(&Polygon::ellipse(*p, half, half, 0.0, 12), bit);
        }
    }
}

impl MapRaster {
    /// Rasterize `net` at `px_per_m` pixels per metre with a margin of `margin` metres.
    pub fn from_net(net: &RoadNet, px_per_m: f64, margin: f64) -> MapRaster {
        let (lo, hi) = net.bounds();
        let grid = Grid::covering(
            [lo[0] - margin, lo[1] - margin],
            [hi[0] + margin, hi[1] + margin],
            px_per_m,
        );
        let mut r = MapRaster { grid, data: vec![0; grid.width * grid.height] };
        for j in &net.junctions {
            r.fill(&Polygon::new(j.clone()), DRIVABLE);
        }
        for l in &net.lanes {
            stroke(&mut r, &l.shape, l.width / 2.0, DRIVABLE, true);
        }
        let mut by_nodes: HashMap<(&str, &str), usize> = HashMap::new();
        for (i, e) in net.edges.iter().enumerate().filter(|(_, e)| !e.internal) {
            by_nodes.insert((e.from.as_str(), e.to.as_str()), i);
        }
        for e in net.edges.iter().filter(|e| !e.internal) {
            let mut lanes: Vec<&Lane> = e.lanes.iter().map(|&i| &net.lanes[i]).collect();
            lanes.sort_by_key(|l| l.index);
            for w in lanes.windows(2) {
                // border between lane i (right) and i+1 (left): the right lane's left edge
                let line = offset(&w[0].shape, w[0].width / 2.0);
                stroke(&mut r, &line, DIVIDER_WIDTH / 2.0, LANE_DIVIDER, false);
            }
            if by_nodes.contains_key(&(e.to.as_str(), e.from.as_str()))
                && let Some(left) = lanes.last()
            {
                let line = offset(&left.shape, left.width / 2.0);
                stroke(&mut r, &line, DIVIDER_WIDTH / 2.0, ROAD_DIVIDER, false);
            }
        }
        r
    }

    fn fill(&mut self, poly: &Polygon, bit: u8) {
        let w = self.grid.width;
        let data = &mut self.data;
        motionkit_geometry::raster::polygon_spans(&self.grid, poly, |row, c0, c1| {
            for v in &mut data[row * w + c0..row * w + c1] {
                *v |= bit;
            }
        });
    }

    /// Layer bits at a world point (0 outside the raster).
    pub fn at(&self, p: P2) -> u8 {
        self.grid.cell(p).map(|(r, c)| self.data[r * self.grid.width + c]).unwrap_or(0)
    }

    pub fn drivable(&self, p: P2) -> bool {
        self.at(p) & DRIVABLE != 0
    }

    /// A heading-aligned crop: `size x size` pixels covering local `x` (forward) in
    /// `[x0, x1]` and `y` (left) in `[y0, y1]` around `pose`. Output is channel-major
    /// `[LAYERS.len(), size, size]` of 0/1; row 0 is the far front (`x1`), column 0 the far
    /// left (`y1`), so "up" in the image is the vehicle's heading. Nearest-pixel sampling.
    pub fn crop(&self, pose: Se2, extent: [f64; 4], size: usize, out: &mut [f32]) {
        let [x0, x1, y0, y1] = extent;
        let (dx, dy) = ((x1 - x0) / size as f64, (y1 - y0) / size as f64);
        let plane = size * size;
        for r in 0..size {
            let lx = x1 - (r as f64 + 0.5) * dx;
            for c in 0..size {
                let ly = y1 - (c as f64 + 0.5) * dy;
                let v = self.at(pose.apply([lx, ly]));
                for (k, bit) in LAYERS.iter().enumerate() {
                    out[k * plane + r * size + c] = if v & bit != 0 { 1.0 } else { 0.0 };
                }
            }
        }
    }

    /// The map layers at a world point, interpolated bilinearly between pixel centres (pixels
    /// outside the raster are 0), `[drivable, lane divider, road divider]` in `[0, 1]`, with
    /// their gradients `[d/dx, d/dy]` (per metre, world frame). The reads change continuously
    /// as the point moves, so a patch of them resolves positions finer than its spacing.
    pub fn bilinear(&self, p: P2) -> BilinearRead {
        let [c, r] = self.grid.world_to_pixel(p);
        let (c, r) = (c - 0.5, r - 0.5);
        let (c0, r0) = (c.floor(), r.floor());
        let (fc, fr) = ((c - c0) as f32, (r - r0) as f32);
        let (w, h) = (self.grid.width as i64, self.grid.height as i64);
        let mut read = BilinearRead::default();
        let inv = 1.0 / self.grid.res as f32;
        for (dr, wr, dwr) in [(0, 1.0 - fr, -1.0), (1, fr, 1.0)] {
            for (dc, wc, dwc) in [(0, 1.0 - fc, -1.0), (1, fc, 1.0)] {
                let (row, col) = (r0 as i64 + dr, c0 as i64 + dc);
                if row < 0 || col < 0 || row >= h || col >= w {
                    continue;
                }
                let v = self.data[row as usize * self.grid.width + col as usize];
                for (k, bit) in LAYERS.iter().enumerate() {
                    if v & bit != 0 {
                        read.value[k] += wr * wc;
                        // columns grow with x, rows shrink with y (row 0 is the top)
                        read.gradient[k][0] += wr * dwc * inv;
                        read.gradient[k][1] -= dwr * wc * inv;
                    }
                }
            }
        }
        read
    }

    /// [`MapRaster::bilinear`] at each of `points` (local to `pose`): values channel-major
    /// `[LAYERS.len(), points.len()]` into `values` and, when given, the gradients with
    /// respect to each world point, `[LAYERS.len(), points.len(), 2]`, into `gradients`.
    pub fn patch(
        &self,
        pose: Se2,
        points: &[P2],
        values: &mut [f32],
        gradients: Option<&mut [f32]>,
    ) {
        let n = points.len();
        let mut gradients = gradients;
        for (i, local) in points.iter().enumerate() {
            let read = self.bilinear(pose.apply(*local));
            for k in 0..LAYERS.len() {
                values[k * n + i] = read.value[k];
                if let Some(g) = gradients.as_deref_mut() {
                    g[(k * n + i) * 2..(k * n + i) * 2 + 2].copy_from_slice(&read.gradient[k]);
                }
            }
        }
    }

    /// Fraction of the oriented box's area on drivable ground, from an `n x n` sample grid.
    pub fn drivable_fraction(&self, b: &motionkit_geometry::OrientedBox, n: usize) -> f64 {
        let pose = b.pose();
        let mut inside = 0;
        for i in 0..n {
            for j in 0..n {
                let u = ((i as f64 + 0.5) / n as f64 - 0.5) * b.length;
                let v = ((j as f64 + 0.5) / n as f64 - 0.5) * b.width;
                inside += self.drivable(pose.apply([u, v])) as usize;
            }
        }
        inside as f64 / (n * n) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn two_way_road() -> RoadNet {
        // eastbound edge a->b with two lanes at y = -1.6 and y = -4.8; westbound b->a at y = 1.6
        let lane = |id: &str, edge: &str, index, y: f64, rev: bool| Lane {
            id: id.into(),
            edge: edge.into(),
            index,
            internal: false,
            width: 3.2,
            speed: 13.9,
            cars: true,
            shape: if rev { vec![[100.0, y], [0.0, y]] } else { vec![[0.0, y], [100.0, y]] },
            succ: vec![],
        };
        RoadNet {
            name: "t".into(),
            lanes: vec![
                lane("e_0", "e", 0, -4.8, false),
                lane("e_1", "e", 1, -1.6, false),
                lane("w_0", "w", 0, 1.6, true),
            ],
            edges: vec![
                Edge {
                    id: "e".into(),
                    from: "a".into(),
                    to: "b".into(),
                    internal: false,
                    lanes: vec![0, 1],
                },
                Edge {
                    id: "w".into(),
                    from: "b".into(),
                    to: "a".into(),
                    internal: false,
                    lanes: vec![2],
                },
            ],
            junctions: vec![],
        }
    }

    #[test]
    fn rasterized_layers_sit_where_the_lanes_are() {
        let net = two_way_road();
        let r = MapRaster::from_net(&net, 4.0, 2.0);
        assert_eq!(r.grid.res, 0.25);
        // drivable from y = -6.4 to 3.2, not beyond
        assert!(r.drivable([50.0, -6.2]) && r.drivable([50.0, 3.0]) && r.drivable([50.0, 0.0]));
        assert!(!r.drivable([50.0, -6.8]) && !r.drivable([50.0, 3.6]));
        // lane divider between the two eastbound lanes at y = -3.2
        assert!(r.at([50.0, -3.2]) & LANE_DIVIDER != 0);
        assert!(r.at([50.0, -1.6]) & LANE_DIVIDER == 0);
        // road divider at y = 0 (left border of the eastbound edge and of the westbound one)
        assert!(r.at([50.0, 0.0]) & ROAD_DIVIDER != 0);
        assert!(r.at([50.0, -3.2]) & ROAD_DIVIDER == 0);
    }

    #[test]
    fn bilinear_reads_move_smoothly_across_the_road_edge_and_patches_are_heading_aligned() {
        let net = two_way_road();
        let r = MapRaster::from_net(&net, 4.0, 2.0);
        // the westbound lane's outer edge is at y = 3.2: inside 1, outside 0, half on the edge
        let value = |p: P2, k: usize| r.bilinear(p).value[k];
        assert_eq!(value([50.0, 2.0], 0), 1.0);
        assert_eq!(value([50.0, 5.0], 0), 0.0);
        assert!((value([50.0, 3.2], 0) - 0.5).abs() < 1e-6);
        // between pixel centres the read is linear: a quarter pixel out of the edge, 0.25
        assert!((value([50.0, 3.2 + 0.0625], 0) - 0.25).abs() < 1e-6);
        // its gradient: -1 per pixel (0.25 m) across the edge, none along the road
        let g = r.bilinear([50.0, 3.2 + 0.0625]).gradient[0];
        assert!((g[1] + 4.0).abs() < 1e-4 && g[0].abs() < 1e-6, "{g:?}");
        // and it matches finite differences where the read is not at a pixel centre
        for p in [[50.3, 3.13], [20.1, -6.31], [77.7, 0.11]] {
            for k in 0..3 {
                let read = r.bilinear(p);
                let h = 1e-3;
                let dx =
                    (value([p[0] + h, p[1]], k) - value([p[0] - h, p[1]], k)) / (2.0 * h) as f32;
                let dy =
                    (value([p[0], p[1] + h], k) - value([p[0], p[1] - h], k)) / (2.0 * h) as f32;
                assert!((read.gradient[k][0] - dx).abs() < 1e-2, "{p:?} {k}: {read:?} vs {dx}");
                assert!((read.gradient[k][1] - dy).abs() < 1e-2, "{p:?} {k}: {read:?} vs {dy}");
            }
        }
        // the divider between the eastbound lanes (y = -3.2) is on the lane-divider layer
        assert_eq!(value([50.0, -3.2], 1), 1.0);
        assert_eq!(value([50.0, -1.6], 1), 0.0);
        // a westbound patch 0.6 m right of its lane's centre: its left is -y (the eastbound
        // lanes), its right +y; columns every metre from 4 m left (column 0) to 4 m right
        let (rows, cols) = (3, 9);
        let mut out = vec![0.0; 3 * rows * cols];
        let pose = Se2::new(50.0, 1.0, std::f64::consts::PI);
        let points = patch_points([0.0, 10.0, -4.0, 4.0], rows, cols);
        assert_eq!(points[0], [10.0, 4.0]);
        assert_eq!(points[rows * cols - 1], [0.0, -4.0]);
        r.patch(pose, &points, &mut out, None);
        let at = |k: usize, row: usize, col: usize| out[k * rows * cols + row * cols + col];
        assert_eq!(at(0, 0, 0), 1.0, "4 m left is y = -3: road");
        assert_eq!(at(0, 2, cols - 1), 0.0, "4 m right is y = 5: off the road");
        assert_eq!(at(2, 1, 3), 1.0, "1 m left is y = 0, the divider of the two directions");
        assert_eq!(at(2, 1, 4), 0.0, "the vehicle's own position is not on it");
        assert_eq!(at(1, 1, 4), 0.0, "the westbound road has one lane: no lane divider");
    }

    #[test]
    fn crop_is_heading_aligned() {
        let net = two_way_road();
        let r = MapRaster::from_net(&net, 4.0, 2.0);
        let size = 32;
        let mut out = vec![0.0; 3 * size * size];
        // facing west at (50, 1.6): the road extends ahead; left of us (south, y<...)... the
        // westbound car's left is -y: eastbound lanes are on its left, off-road on its right.
        r.crop(Se2::new(50.0, 1.6, std::f64::consts::PI), [-8.0, 8.0, -8.0, 8.0], size, &mut out);
        let at = |row: usize, col: usize| out[row * size + col];
        // straight ahead, on the lane: drivable
        assert_eq!(at(0, size / 2), 1.0);
        // 7.5 m to the left (-y world, y = -5.9): drivable; 7.5 m to the right (y = 9.1): not
        assert_eq!(at(size / 2, 0), 1.0);
        assert_eq!(at(size / 2, size - 1), 0.0);
    }

    #[test]
    fn projection_and_paths() {
        let pts = vec![[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]];
        let p = project(&pts, [12.0, 5.0]);
        assert!((p.s - 15.0).abs() < 1e-9 && (p.dist - 2.0).abs() < 1e-9);
        assert!((p.heading - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
        let cum = arc_lengths(&pts);
        let (q, _) = point_at(&pts, &cum, 25.0);
        assert!((q[1] - 15.0).abs() < 1e-9, "extrapolates past the end: {q:?}");
        assert_eq!(resample(&pts, 0.4).len(), 51);
        let off = offset(&[[0.0, 0.0], [10.0, 0.0]], 2.0);
        assert_eq!(off[0], [0.0, 2.0]);
    }
}

//! Obstacles a user describes without a raster: polygons and wall segments, in JSON or WKT,
//! rasterized into a scene's map so that obstacle guidance and the map feature grid see them.
//!
//! JSON: `{"polygons": [[[x, y], ...], ...], "segments": [[[x0, y0], [x1, y1]], ...],
//! "segment_width": 0.3}` (every key optional; metres, the scene's world frame).
//! WKT: one geometry per line, `POLYGON ((x y, x y, ...))` or `LINESTRING (x y, x y, ...)`
//! (a polyline of walls); `#` starts a comment. Segments become rectangles `segment_width`
//! wide (default 0.3 m).

use std::path::Path;

use motionkit_geometry::{Grid, P2, Polygon};
use serde::Deserialize;

use crate::scene::{MapLayer, Scene};
use crate::{Result, invalid};

/// Default width of a wall segment (m).
pub const SEGMENT_WIDTH: f64 = 0.3;
/// Resolution of the rasterized map (pixels per metre, as ORCA-Maps) and its margin around
/// the agents and obstacles (m).
pub const PX_PER_M: f64 = 10.0;
pub const MARGIN: f64 = 10.0;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ObstacleFile {
    #[serde(default)]
    polygons: Vec<Vec<P2>>,
    #[serde(default)]
    segments: Vec<[P2; 2]>,
    #[serde(default = "default_width")]
    segment_width: f64,
}

fn default_width() -> f64 {
    SEGMENT_WIDTH
}

/// The rectangle of width `w` around the segment `a`-`b`.
fn wall(a: P2, b: P2, w: f64) -> Option<Polygon> {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len = dx.hypot(dy);
    if len < 1e-9 {
        return None;
    }
    let (nx, ny) = (-dy / len * w / 2.0, dx / len * w / 2.0);
    Some(Polygon::new(vec![
        [a[0] + nx, a[1] + ny],
        [b[0] + nx, b[1] + ny],
        [b[0] - nx, b[1] - ny],
        [a[0] - nx, a[1] - ny],
    ]))
}

/// Read obstacles from a `.json` or a WKT file (any other extension).
pub fn read(path: &Path) -> Result<Vec<Polygon>> {
    let text =
        std::fs::read_to_string(path).map_err(|e| invalid(path, format!("cannot read: {e}")))?;
    let is_json =
        path.extension().is_some_and(|x| x == "json") || text.trim_start().starts_with('{');
    let polygons =
        if is_json { from_json(&text) } else { from_wkt(&text) }.map_err(|m| invalid(path, m))?;
    if polygons.is_empty() {
        return Err(invalid(path, "no obstacle: expected polygons or segments"));
    }
    Ok(polygons)
}

fn check_points(points: &[P2], what: &str) -> std::result::Result<(), String> {
    if let Some(p) = points.iter().find(|p| !(p[0].is_finite() && p[1].is_finite())) {
        return Err(format!("{what}: the point {p:?} is not finite"));
    }
    Ok(())
}

fn from_json(text: &str) -> std::result::Result<Vec<Polygon>, String> {
    let f: ObstacleFile = serde_json::from_str(text).map_err(|e| {
        format!("not an obstacle file ({e}); expected {{\"polygons\": [[[x, y], ...]], \"segments\": [[[x0, y0], [x1, y1]]]}}")
    })?;
    if !(f.segment_width.is_finite() && f.segment_width > 0.0) {
        return Err(format!(
            "segment_width: expected a positive width in metres, found {}",
            f.segment_width
        ));
    }
    let mut out = Vec::new();
    for (k, p) in f.polygons.into_iter().enumerate() {
        if p.len() < 3 {
            return Err(format!("polygons[{k}]: expected at least 3 points, found {}", p.len()));
        }
        check_points(&p, &format!("polygons[{k}]"))?;
        out.push(Polygon::new(p));
    }
    for (k, [a, b]) in f.segments.into_iter().enumerate() {
        check_points(&[a, b], &format!("segments[{k}]"))?;
        out.extend(wall(a, b, f.segment_width));
    }
    Ok(out)
}

/// The points of a WKT coordinate list `x y, x y, ...`.
fn wkt_points(body: &str, line: usize) -> std::result::Result<Vec<P2>, String> {
    body.split(',')
        .map(|pair| {
            let v: Vec<f64> = pair
                .split_whitespace()
                .map(str::parse)
                .collect::<std::result::Result<_, _>>()
                .map_err(|_| {
                    format!("line {line}: '{}' is not a coordinate pair 'x y'", pair.trim())
                })?;
            match v[..] {
                [x, y] if x.is_finite() && y.is_finite() => Ok([x, y]),
                _ => Err(format!("line {line}: '{}' is not a coordinate pair 'x y'", pair.trim())),
            }
        })
        .collect()
}

fn from_wkt(text: &str) -> std::result::Result<Vec<Polygon>, String> {
    let mut out = Vec::new();
    for (ln, raw) in text.lines().enumerate() {
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let upper = line.to_ascii_uppercase();
        let inner = |prefix: &str,
                     open: &str,
                     close: &str|
         -> std::result::Result<String, String> {
            let rest = line[prefix.len()..].trim();
            rest.strip_prefix(open)
                .and_then(|r| r.strip_suffix(close))
                .map(str::to_string)
                .ok_or_else(|| format!("line {}: expected {prefix} {open}x y, ...{close}", ln + 1))
        };
        if upper.starts_with("POLYGON") {
            // the outer ring only (holes are not obstacles)
            let rings = inner("POLYGON", "((", "))")?;
            let outer = rings.split("),").next().unwrap_or("");
            let mut p = wkt_points(outer, ln + 1)?;
            if p.len() > 1 && p.first() == p.last() {
                p.pop();
            }
            if p.len() < 3 {
                return Err(format!("line {}: a polygon needs at least 3 points", ln + 1));
            }
            out.push(Polygon::new(p));
        } else if upper.starts_with("LINESTRING") {
            let p = wkt_points(&inner("LINESTRING", "(", ")")?, ln + 1)?;
            if p.len() < 2 {
                return Err(format!("line {}: a linestring needs at least 2 points", ln + 1));
            }
            out.extend(p.windows(2).filter_map(|w| wall(w[0], w[1], SEGMENT_WIDTH)));
        } else {
            let head: String = line.chars().take(20).collect();
            return Err(format!("line {}: expected POLYGON or LINESTRING, found '{head}'", ln + 1));
        }
    }
    Ok(out)
}

/// Add `obstacles` to the scene and rasterize all of its obstacles into its map, on a grid at
/// [`PX_PER_M`] covering the agents and the obstacles with a [`MARGIN`]. A map the scene already
/// has is replaced by one that holds its obstacle cells too.
pub fn attach(scene: &mut Scene, obstacles: Vec<Polygon>) {
    scene.obstacles.extend(obstacles);
    let points = scene
        .agents
        .iter()
        .flat_map(|a| a.xy.iter().copied())
        .chain(scene.obstacles.iter().flat_map(|p| p.points.iter().copied()));
    let (lo, hi) = points.fold(([f64::MAX; 2], [f64::MIN; 2]), |(lo, hi), p| {
        ([lo[0].min(p[0]), lo[1].min(p[1])], [hi[0].max(p[0]), hi[1].max(p[1])])
    });
    let grid = Grid::covering(
        [lo[0] - MARGIN, lo[1] - MARGIN],
        [hi[0] + MARGIN, hi[1] + MARGIN],
        PX_PER_M,
    );
    let mut layer = MapLayer::from_obstacles(grid, &scene.obstacles);
    if let Some(old) = &scene.map {
        for (r, c) in (0..grid.height).flat_map(|r| (0..grid.width).map(move |c| (r, c))) {
            let p = grid.center(r, c);
            if old.blocked(p) {
                layer.occupancy.data[r * grid.width + c] = 1;
            }
        }
    }
    scene.map = Some(layer);
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(name: &str, text: &str) -> motionkit_base::fs::ScratchPath {
        motionkit_base::fs::ScratchPath::file("mk-obstacles", name, text.as_bytes()).unwrap()
    }

    #[test]
    fn json_and_wkt_obstacles_are_read() {
        let j = write(
            "o.json",
            r#"{"polygons": [[[0, 0], [2, 0], [2, 1], [0, 1]]], "segments": [[[5, -1], [5, 3]]], "segment_width": 0.4}"#,
        );
        let o = read(&j).unwrap();
        assert_eq!(o.len(), 2);
        assert!(o[1].contains([5.1, 1.0]) && !o[1].contains([5.3, 1.0]), "a 0.4 m wall");
        let w = write(
            "o.wkt",
            "# a box and an L-shaped wall\nPOLYGON ((0 0, 2 0, 2 1, 0 1, 0 0))\nLINESTRING (5 -1, 5 3, 8 3)\n",
        );
        let o = read(&w).unwrap();
        assert_eq!(o.len(), 3);
        assert!(o[0].contains([1.0, 0.5]) && o[2].contains([6.5, 3.0]));
        // errors name the line or field
        let e = read(&write("bad.wkt", "POLYGON ((0 0, 1 x, 2 2))\n")).unwrap_err().to_string();
        assert!(e.contains("line 1") && e.contains("'1 x'"), "{e}");
        let e = read(&write("bad2.wkt", "CIRCLE (0 0, 1)\n")).unwrap_err().to_string();
        assert!(e.contains("expected POLYGON or LINESTRING"), "{e}");
        let e = read(&write("bad.json", r#"{"polygons": [[[0, 0], [1, 1]]]}"#))
            .unwrap_err()
            .to_string();
        assert!(e.contains("polygons[0]") && e.contains("at least 3"), "{e}");
        let e = read(&write("bad2.json", r#"{"walls": []}"#)).unwrap_err().to_string();
        assert!(e.contains("walls"), "{e}");
    }

    #[test]
    fn attached_obstacles_block_the_map_where_they_are() {
        let mut scene = Scene {
            name: "s".into(),
            dt: 0.1,
            frames: 2,
            agents: vec![crate::scene::Track {
                id: 0,
                radius: 0.3,
                first_frame: 0,
                xy: vec![[-3.0, 0.0], [-2.9, 0.0]],
            }],
            obstacles: vec![],
            map: None,
        };
        attach(
            &mut scene,
            vec![Polygon::new(vec![[0.0, -1.0], [2.0, -1.0], [2.0, 1.0], [0.0, 1.0]])],
        );
        let map = scene.map.as_ref().unwrap();
        assert!(map.blocked([1.0, 0.0]) && !map.blocked([-3.0, 0.0]) && !map.blocked([3.0, 0.0]));
        // a second file adds to the obstacles and keeps the first ones blocked
        attach(&mut scene, vec![Polygon::new(vec![[4.0, 4.0], [5.0, 4.0], [5.0, 5.0]])]);
        let map = scene.map.as_ref().unwrap();
        assert!(map.blocked([1.0, 0.0]) && map.blocked([4.7, 4.2]) && scene.obstacles.len() == 2);
    }
}

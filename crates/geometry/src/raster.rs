//! Occupancy rasters: a world<->pixel transform (row 0 at the top, +y up in the world) and polygon
//! rasterization.

use serde::{Deserialize, Serialize};

use crate::P2;
use crate::shapes::Polygon;

/// Pixel grid geometry. Pixel `(row, col)` covers world x in `[x0 + col*res, x0 + (col+1)*res)`
/// and world y in `[y1 - (row+1)*res, y1 - row*res)`, where `y1 = y0 + height*res` is the top edge.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Grid {
    /// World coordinates of the bottom-left corner of the raster.
    pub origin: P2,
    /// Metres per pixel.
    pub res: f64,
    pub width: usize,
    pub height: usize,
}

impl Grid {
    /// A grid covering the world rectangle `[lo, hi]` at `px_per_m` pixels per metre.
    pub fn covering(lo: P2, hi: P2, px_per_m: f64) -> Self {
        let res = 1.0 / px_per_m;
        Self {
            origin: lo,
            res,
            width: ((hi[0] - lo[0]) / res).ceil().max(1.0) as usize,
            height: ((hi[1] - lo[1]) / res).ceil().max(1.0) as usize,
        }
    }

    /// Continuous pixel coordinates `(col, row)` of a world point (pixel centres at `.5`).
    pub fn world_to_pixel(&self, p: P2) -> P2 {
        let top = self.origin[1] + self.height as f64 * self.res;
        [(p[0] - self.origin[0]) / self.res, (top - p[1]) / self.res]
    }

    /// World point of continuous pixel coordinates `(col, row)`.
    pub fn pixel_to_world(&self, c: P2) -> P2 {
        let top = self.origin[1] + self.height as f64 * self.res;
        [self.origin[0] + c[0] * self.res, top - c[1] * self.res]
    }

    /// World centre of pixel `(row, col)`.
    pub fn center(&self, row: usize, col: usize) -> P2 {
        self.pixel_to_world([col as f64 + 0.5, row as f64 + 0.5])
    }

    /// The `(row, col)` containing a world point, if inside.
    pub fn cell(&self, p: P2) -> Option<(usize, usize)> {
        let [c, r] = self.world_to_pixel(p);
        (c >= 0.0 && r >= 0.0 && (c as usize) < self.width && (r as usize) < self.height)
            .then_some((r as usize, c as usize))
    }

    /// World coordinates normalized to [-1, 1] over the raster extent (x right, y down as rows),
    /// the convention of `motionkit_core::nn::bilinear_query`.
    pub fn normalized(&self, p: P2) -> P2 {
        let [c, r] = self.world_to_pixel(p);
        [2.0 * c / self.width as f64 - 1.0, 2.0 * r / self.height as f64 - 1.0]
    }
}

/// Visit the pixels of `grid` whose centres lie inside `poly` as row spans `f(row, col0, col1)`
/// (columns `col0..col1`), by scanline crossings at pixel-centre heights.
pub fn polygon_spans(g: &Grid, poly: &Polygon, mut f: impl FnMut(usize, usize, usize)) {
    let (lo, hi) = poly.bounds();
    let r1 = g.world_to_pixel(lo)[1];
    let r0 = g.world_to_pixel(hi)[1];
    let clampr = |v: f64| (v.floor().max(0.0) as usize).min(g.height);
    let n = poly.points.len();
    let mut xs: Vec<f64> = Vec::new();
    for row in clampr(r0)..(clampr(r1) + 1).min(g.height) {
        let y = g.center(row, 0)[1];
        xs.clear();
        for i in 0..n {
            let (a, b) = (poly.points[i], poly.points[(i + 1) % n]);
            if (a[1] > y) != (b[1] > y) {
                xs.push(a[0] + (y - a[1]) * (b[0] - a[0]) / (b[1] - a[1]));
            }
        }
        xs.sort_by(|a, b| a.total_cmp(b));
        for pair in xs.chunks_exact(2) {
            // pixel centres x_c = x0 + (col + .5) res within [pair0, pair1)
            let start = ((pair[0] - g.origin[0]) / g.res - 0.5).ceil().max(0.0) as usize;
            let end =
                (((pair[1] - g.origin[0]) / g.res - 0.5).ceil().max(0.0) as usize).min(g.width);
            if start < end {
                f(row, start, end);
            }
        }
    }
}

/// A single-layer raster of `u8` values (row-major).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Raster {
    pub grid: Grid,
    pub data: Vec<u8>,
}

impl Raster {
    pub fn new(grid: Grid, fill: u8) -> Self {
        Self { grid, data: vec![fill; grid.width * grid.height] }
    }

    pub fn get(&self, row: usize, col: usize) -> u8 {
        self.data[row * self.grid.width + col]
    }

    /// Value at a world point; `outside` beyond the raster.
    pub fn at(&self, p: P2, outside: u8) -> u8 {
        self.grid.cell(p).map(|(r, c)| self.get(r, c)).unwrap_or(outside)
    }

    /// Set every pixel whose centre lies inside `poly` to `value`.
    pub fn fill_polygon(&mut self, poly: &Polygon, value: u8) {
        let w = self.grid.width;
        let data = &mut self.data;
        polygon_spans(&self.grid, poly, |row, c0, c1| data[row * w + c0..row * w + c1].fill(value));
    }

    /// Fraction of pixels equal to `value`.
    pub fn fraction(&self, value: u8) -> f64 {
        self.data.iter().filter(|&&v| v == value).count() as f64 / self.data.len().max(1) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::OrientedBox;

    #[test]
    fn world_pixel_round_trip_and_orientation() {
        let g = Grid::covering([-10.0, -5.0], [10.0, 5.0], 4.0);
        assert_eq!((g.width, g.height), (80, 40));
        let p = [3.3, -1.7];
        let q = g.pixel_to_world(g.world_to_pixel(p));
        assert!((p[0] - q[0]).abs() < 1e-12 && (p[1] - q[1]).abs() < 1e-12);
        // top-left pixel is at the world's (min x, max y)
        let c = g.center(0, 0);
        assert!((c[0] + 9.875).abs() < 1e-12 && (c[1] - 4.875).abs() < 1e-12);
        assert_eq!(g.cell([-9.9, 4.9]), Some((0, 0)));
        assert_eq!(g.cell([9.9, -4.9]), Some((39, 79)));
        assert_eq!(g.cell([10.1, 0.0]), None);
        let n = g.normalized([0.0, 0.0]);
        assert!(n[0].abs() < 1e-12 && n[1].abs() < 1e-12);
        let n = g.normalized([-10.0, 5.0]);
        assert!((n[0] + 1.0).abs() < 1e-12 && (n[1] + 1.0).abs() < 1e-12);
    }

    #[test]
    fn rasterized_polygon_matches_area_and_pixel_centres() {
        let g = Grid::covering([-10.0, -10.0], [10.0, 10.0], 10.0);
        let b = OrientedBox::new([1.0, -2.0], 0.5, 6.0, 3.0);
        let mut r = Raster::new(g, 0);
        r.fill_polygon(&b.polygon(), 1);
        let area = r.data.iter().filter(|&&v| v == 1).count() as f64 * g.res * g.res;
        assert!((area - 18.0).abs() < 0.3, "rasterized area {area}");
        // every pixel agrees with the exact centre-in-polygon test
        for row in 0..g.height {
            for col in 0..g.width {
                let inside = b.polygon().contains(g.center(row, col));
                assert_eq!(r.get(row, col) == 1, inside, "pixel {row},{col}");
            }
        }
        let tri = Polygon::new(vec![[-9.0, -9.0], [-3.0, -9.0], [-9.0, -1.0]]);
        r.fill_polygon(&tri, 2);
        assert_eq!(r.at([-8.0, -8.0], 0), 2);
        assert_eq!(r.at([-4.0, -2.0], 0), 0);
        assert_eq!(r.at([50.0, 0.0], 9), 9);
    }
}

/// Exact 1D squared Euclidean distance transform (Felzenszwalb & Huttenlocher) of `f` in place.
fn edt_1d(f: &mut [f64], v: &mut [usize], z: &mut [f64], d: &mut [f64]) {
    let n = f.len();
    if n == 0 {
        return;
    }
    let mut k = 0usize;
    v[0] = 0;
    z[0] = f64::NEG_INFINITY;
    z[1] = f64::INFINITY;
    let s_of = |f: &[f64], q: usize, p: usize| {
        ((f[q] + (q * q) as f64) - (f[p] + (p * p) as f64)) / (2.0 * q as f64 - 2.0 * p as f64)
    };
    for q in 1..n {
        let mut s = s_of(f, q, v[k]);
        // z[0] = -inf, so this stops at k = 0 at the latest
        while s <= z[k] {
            k -= 1;
            s = s_of(f, q, v[k]);
        }
        k += 1;
        v[k] = q;
        z[k] = s;
        z[k + 1] = f64::INFINITY;
    }
    k = 0;
    for q in 0..n {
        while z[k + 1] < q as f64 {
            k += 1;
        }
        let p = v[k];
        d[q] = (q as f64 - p as f64).powi(2) + f[p];
    }
    f.copy_from_slice(&d[..n]);
}

/// Euclidean distance (in metres) from every pixel centre to the nearest pixel with `target`
/// set; `f64::INFINITY`-free: pixels far from any target get the image diagonal.
pub fn distance_to(mask: &[bool], width: usize, height: usize, res: f64) -> Vec<f64> {
    let inf = ((width * width + height * height) as f64) * 4.0 + 1.0;
    let mut g: Vec<f64> = mask.iter().map(|&m| if m { 0.0 } else { inf }).collect();
    let n = width.max(height);
    let (mut v, mut z, mut d, mut f) =
        (vec![0usize; n], vec![0f64; n + 1], vec![0f64; n], vec![0f64; n]);
    for c in 0..width {
        for r in 0..height {
            f[r] = g[r * width + c];
        }
        edt_1d(&mut f[..height], &mut v, &mut z, &mut d);
        for r in 0..height {
            g[r * width + c] = f[r];
        }
    }
    for r in 0..height {
        edt_1d(&mut g[r * width..(r + 1) * width], &mut v, &mut z, &mut d);
    }
    g.into_iter().map(|x| x.min(inf).sqrt() * res).collect()
}

impl Raster {
    /// Signed distance (metres) to the boundary between `value` pixels and the rest: positive
    /// outside `value` regions, negative inside (pixel-centre approximation, +-res/2).
    pub fn signed_distance(&self, value: u8) -> Vec<f64> {
        let (w, h, res) = (self.grid.width, self.grid.height, self.grid.res);
        let inside: Vec<bool> = self.data.iter().map(|&v| v == value).collect();
        let outside: Vec<bool> = inside.iter().map(|&b| !b).collect();
        let d_out = distance_to(&inside, w, h, res);
        let d_in = distance_to(&outside, w, h, res);
        d_out
            .iter()
            .zip(&d_in)
            .zip(&inside)
            .map(|((&o, &i), &is_in)| if is_in { -i + res / 2.0 } else { o - res / 2.0 })
            .collect()
    }
}

#[cfg(test)]
mod sdf_tests {
    use super::*;
    use crate::shapes::Polygon;

    #[test]
    fn distance_transform_is_exact_and_signed() {
        // brute force comparison on a random-ish mask
        let (w, h) = (23usize, 17usize);
        let mask: Vec<bool> = (0..w * h).map(|i| (i * 7919 + 13) % 37 == 0).collect();
        let d = distance_to(&mask, w, h, 0.5);
        for r in 0..h {
            for c in 0..w {
                let mut best = f64::INFINITY;
                for r2 in 0..h {
                    for c2 in 0..w {
                        if mask[r2 * w + c2] {
                            best = best.min(
                                (((r as f64 - r2 as f64).powi(2) + (c as f64 - c2 as f64).powi(2))
                                    .sqrt())
                                    * 0.5,
                            );
                        }
                    }
                }
                assert!(
                    (d[r * w + c] - best).abs() < 1e-9,
                    "({r},{c}): {} vs {best}",
                    d[r * w + c]
                );
            }
        }
        // a square obstacle: signed distance about the distance to its edge
        let g = Grid::covering([-5.0, -5.0], [5.0, 5.0], 10.0);
        let mut ras = Raster::new(g, 0);
        ras.fill_polygon(
            &Polygon::new(vec![[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]]),
            1,
        );
        let sdf = ras.signed_distance(1);
        let at = |p: [f64; 2]| {
            let (r, c) = g.cell(p).unwrap();
            sdf[r * g.width + c]
        };
        assert!((at([3.05, 0.05]) - 2.0).abs() < 0.11, "{}", at([3.05, 0.05]));
        assert!((at([0.05, 0.05]) + 0.95).abs() < 0.11, "{}", at([0.05, 0.05]));
    }
}

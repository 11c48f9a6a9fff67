//! A small software renderer for 3D meshes: a perspective camera, a z-buffer, flat Lambert
//! shading with per-vertex colours, and a checkered floor at z = 0 (Z up). Enough to look at
//! skinned bodies in pictures and GIFs without a GPU or a display.

use motionkit_geometry::rot3::{self, V3};

use crate::canvas::{Canvas, Rgb, View};

/// A pinhole camera looking from `eye` at `target` (Z up).
#[derive(Clone, Debug)]
pub struct Camera {
    pub eye: V3,
    pub target: V3,
    /// Vertical field of view in degrees.
    pub fov_y: f64,
    pub width: usize,
    pub height: usize,
}

impl Camera {
    /// A camera `distance` from `target`, at `azimuth` (radians, 0 = looking along +Y) and
    /// `elevation` above the horizon.
    pub fn orbit(
        target: V3,
        distance: f64,
        azimuth: f64,
        elevation: f64,
        width: usize,
        height: usize,
    ) -> Camera {
        let dir =
            [azimuth.sin() * elevation.cos(), -azimuth.cos() * elevation.cos(), elevation.sin()];
        Camera {
            eye: rot3::add(target, rot3::scale(dir, distance)),
            target,
            fov_y: 40.0,
            width,
            height,
        }
    }

    fn basis(&self) -> (V3, V3, V3) {
        let f = rot3::sub(self.target, self.eye);
        let f = rot3::scale(f, 1.0 / rot3::norm(f));
        let r = rot3::cross(f, [0.0, 0.0, 1.0]);
        let r = rot3::scale(r, 1.0 / rot3::norm(r).max(1e-9));
        let u = rot3::cross(r, f);
        (r, u, f)
    }

    /// Pixel coordinates and depth of a world point (`None` behind the camera).
    pub fn project(&self, p: V3) -> Option<[f64; 3]> {
        let (r, u, f) = self.basis();
        let d = rot3::sub(p, self.eye);
        let z = rot3::dot(d, f);
        if z < 1e-3 {
            return None;
        }
        let k = self.height as f64 / 2.0 / (self.fov_y.to_radians() / 2.0).tan();
        Some([
            self.width as f64 / 2.0 + k * rot3::dot(d, r) / z,
            self.height as f64 / 2.0 - k * rot3::dot(d, u) / z,
            z,
        ])
    }
}

/// A canvas with a depth buffer.
pub struct Scene3d {
    pub canvas: Canvas,
    depth: Vec<f64>,
    pub camera: Camera,
}

impl Scene3d {
    pub fn new(camera: Camera, background: Rgb) -> Scene3d {
        let view = View::new(
            [0.0, 0.0],
            [camera.width as f64, camera.height as f64],
            camera.width,
            camera.height,
        );
        let n = camera.width * camera.height;
        Scene3d { canvas: Canvas::new(view, background), depth: vec![f64::INFINITY; n], camera }
    }

    /// Fill a triangle of projected points with colour `c` (z-buffered).
    fn triangle(&mut self, p: [[f64; 3]; 3], c: Rgb) {
        let (w, h) = (self.camera.width as i64, self.camera.height as i64);
        let min_x = p.iter().map(|q| q[0]).fold(f64::INFINITY, f64::min).floor().max(0.0) as i64;
        let max_x =
            (p.iter().map(|q| q[0]).fold(f64::NEG_INFINITY, f64::max).ceil() as i64).min(w - 1);
        let min_y = p.iter().map(|q| q[1]).fold(f64::INFINITY, f64::min).floor().max(0.0) as i64;
        let max_y =
            (p.iter().map(|q| q[1]).fold(f64::NEG_INFINITY, f64::max).ceil() as i64).min(h - 1);
        let area =
            (p[1][0] - p[0][0]) * (p[2][1] - p[0][1]) - (p[2][0] - p[0][0]) * (p[1][1] - p[0][1]);
        if area.abs() < 1e-12 {
            return;
        }
        for y in min_y..=max_y {
            for x in min_x..=max_x {
                let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                let e = |a: usize, b: usize| {
                    (p[b][0] - p[a][0]) * (py - p[a][1]) - (p[b][1] - p[a][1]) * (px - p[a][0])
                };
                let (w0, w1, w2) = (e(1, 2) / area, e(2, 0) / area, e(0, 1) / area);
                if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                    continue;
                }
                let z = w0 * p[0][2] + w1 * p[1][2] + w2 * p[2][2];
                let i = (y * w + x) as usize;
                if z < self.depth[i] {
                    self.depth[i] = z;
                    self.canvas.blend(x, y, c, 1.0);
                }
            }
        }
    }

    /// A checkered floor at z = 0 over `[x0, x1] x [y0, y1]` with `tile`-metre squares.
    pub fn floor(&mut self, lo: [f64; 2], hi: [f64; 2], tile: f64) {
        let (nx, ny) =
            (((hi[0] - lo[0]) / tile).ceil() as i64, ((hi[1] - lo[1]) / tile).ceil() as i64);
        for i in 0..nx {
            for j in 0..ny {
                let (x0, y0) = (lo[0] + i as f64 * tile, lo[1] + j as f64 * tile);
                let q = [
                    [x0, y0, 0.0],
                    [x0 + tile, y0, 0.0],
                    [x0 + tile, y0 + tile, 0.0],
                    [x0, y0 + tile, 0.0],
                ];
                let c = if (i + j) % 2 == 0 { Rgb(205, 205, 200) } else { Rgb(175, 175, 170) };
                let pr: Vec<Option<[f64; 3]>> = q.iter().map(|v| self.camera.project(*v)).collect();
                if let (Some(a), Some(b), Some(cc), Some(d)) = (pr[0], pr[1], pr[2], pr[3]) {
                    // the floor sits slightly behind what stands on it
                    let push = |mut v: [f64; 3]| {
                        v[2] += 1e-3;
                        v
                    };
                    self.triangle([push(a), push(b), push(cc)], c);
                    self.triangle([push(a), push(cc), push(d)], c);
                }
            }
        }
    }

    /// A mesh (`vertices` `[V, 3]`, `faces` `[F, 3]`) with per-vertex colours, flat-shaded by a
    /// light from above and behind the camera.
    pub fn mesh(&mut self, vertices: &[f32], faces: &[u32], colors: &[Rgb]) {
        let v = |i: u32| -> V3 {
            let k = i as usize * 3;
            [vertices[k] as f64, vertices[k + 1] as f64, vertices[k + 2] as f64]
        };
        let projected: Vec<Option<[f64; 3]>> =
            (0..vertices.len() / 3).map(|i| self.camera.project(v(i as u32))).collect();
        let (_, up, forward) = self.camera.basis();
        let light = rot3::sub(rot3::scale(up, 0.8), rot3::scale(forward, 0.6));
        let light = rot3::scale(light, 1.0 / rot3::norm(light));
        for f in faces.chunks_exact(3) {
            let (Some(a), Some(b), Some(c)) =
                (projected[f[0] as usize], projected[f[1] as usize], projected[f[2] as usize])
            else {
                continue;
            };
            let n = rot3::cross(rot3::sub(v(f[1]), v(f[0])), rot3::sub(v(f[2]), v(f[0])));
            let len = rot3::norm(n);
            if len < 1e-15 {
                continue;
            }
            let shade = 0.35 + 0.65 * (rot3::dot(n, light) / len).abs();
            let base = colors[f[0] as usize];
            let s = |x: u8| (x as f64 * shade).round().min(255.0) as u8;
            self.triangle([a, b, c], Rgb(s(base.0), s(base.1), s(base.2)));
        }
    }

    /// Draw points as z-buffered square splats of `radius_px` (0 = one pixel), one colour each.
    pub fn points(&mut self, points: &[V3], colors: &[Rgb], radius_px: i64) {
        let (w, h) = (self.camera.width as i64, self.camera.height as i64);
        for (p, &c) in points.iter().zip(colors) {
            let Some(q) = self.camera.project(*p) else { continue };
            let (cx, cy) = (q[0].floor() as i64, q[1].floor() as i64);
            for y in cy - radius_px..=cy + radius_px {
                for x in cx - radius_px..=cx + radius_px {
                    if x < 0 || y < 0 || x >= w || y >= h {
                        continue;
                    }
                    let i = (y * w + x) as usize;
                    if q[2] < self.depth[i] {
                        self.depth[i] = q[2];
                        self.canvas.blend(x, y, c, 1.0);
                    }
                }
            }
        }
    }
}

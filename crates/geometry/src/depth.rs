//! Depth images of triangle meshes by a software z-buffer, and their back-projection to points.
//!
//! Camera convention (OpenCV): x right, y down, z forward; pixel `(u, v)` has its centre at
//! `(col + 0.5, row + 0.5)`; depth is the z coordinate in the camera frame.

use crate::rot3::V3;

/// A pinhole camera's intrinsics and image size.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pinhole {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: usize,
    pub height: usize,
}

/// A depth image: `depth[row * width + col]`, `f64::INFINITY` where no surface is seen, and
/// the index of the triangle seen at each pixel ([`NO_TRIANGLE`] where none).
#[derive(Clone, Debug, PartialEq)]
pub struct DepthImage {
    pub width: usize,
    pub height: usize,
    pub depth: Vec<f64>,
    pub triangle: Vec<u32>,
}

/// [`DepthImage::triangle`] of a pixel that sees no surface.
pub const NO_TRIANGLE: u32 = u32::MAX;

/// Surfaces nearer than this are clipped (m).
const NEAR: f64 = 1e-3;

/// Render the nearest depth of `triangles` over `vertices` (camera frame) into an image.
/// Triangles with a vertex behind the near plane are skipped; both faces are drawn.
pub fn render_depth(vertices: &[V3], triangles: &[[u32; 3]], camera: &Pinhole) -> DepthImage {
    let (w, h) = (camera.width, camera.height);
    let mut depth = vec![f64::INFINITY; w * h];
    let mut triangle = vec![NO_TRIANGLE; w * h];
    let project =
        |p: V3| [camera.fx * p[0] / p[2] + camera.cx, camera.fy * p[1] / p[2] + camera.cy];
    for (index, tri) in triangles.iter().enumerate() {
        let p = tri.map(|i| vertices[i as usize]);
        if p.iter().any(|q| q[2] <= NEAR) {
            continue;
        }
        let s = p.map(project);
        let area = edge(s[0], s[1], s[2]);
        if area.abs() < 1e-12 {
            continue;
        }
        let lo = |k: usize| s.iter().map(|q| q[k]).fold(f64::INFINITY, f64::min);
        let hi = |k: usize| s.iter().map(|q| q[k]).fold(f64::NEG_INFINITY, f64::max);
        let c0 = (lo(0) - 0.5).ceil().max(0.0) as usize;
        let r0 = (lo(1) - 0.5).ceil().max(0.0) as usize;
        let c1 = ((hi(0) - 0.5).floor()).min(w as f64 - 1.0);
        let r1 = ((hi(1) - 0.5).floor()).min(h as f64 - 1.0);
        if c1 < 0.0 || r1 < 0.0 {
            continue;
        }
        for row in r0..=r1 as usize {
            for col in c0..=c1 as usize {
                let q = [col as f64 + 0.5, row as f64 + 0.5];
                let b = [
                    edge(s[1], s[2], q) / area,
                    edge(s[2], s[0], q) / area,
                    edge(s[0], s[1], q) / area,
                ];
                if b.iter().any(|&x| x < 0.0) {
                    continue;
                }
                // perspective-correct: 1/z is affine in screen space
                let inv_z: f64 = (0..3).map(|k| b[k] / p[k][2]).sum();
                let z = 1.0 / inv_z;
                let cell = &mut depth[row * w + col];
                if z < *cell {
                    *cell = z;
                    triangle[row * w + col] = index as u32;
                }
            }
        }
    }
    DepthImage { width: w, height: h, depth, triangle }
}

fn edge(a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> f64 {
    (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
}

impl DepthImage {
    /// The camera-frame points of every pixel with a surface, row by row.
    pub fn back_project(&self, camera: &Pinhole) -> Vec<V3> {
        let mut out = Vec::new();
        for row in 0..self.height {
            for col in 0..self.width {
                let z = self.depth[row * self.width + col];
                if z.is_finite() {
                    let u = col as f64 + 0.5;
                    let v = row as f64 + 0.5;
                    out.push([(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z]);
                }
            }
        }
        out
    }

    /// The pixel indices (`row * width + col`) that see a surface, in order.
    pub fn covered_pixels(&self) -> Vec<usize> {
        (0..self.depth.len()).filter(|&i| self.depth[i].is_finite()).collect()
    }

    /// The camera-frame point seen at pixel `index` (infinite where none is).
    pub fn point_at(&self, index: usize, camera: &Pinhole) -> V3 {
        let z = self.depth[index];
        let u = (index % self.width) as f64 + 0.5;
        let v = (index / self.width) as f64 + 0.5;
        [(u - camera.cx) / camera.fx * z, (v - camera.cy) / camera.fy * z, z]
    }

    /// Pixels with a surface.
    pub fn covered(&self) -> usize {
        self.depth.iter().filter(|d| d.is_finite()).count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const CAMERA: Pinhole =
        Pinhole { fx: 50.0, fy: 50.0, cx: 32.0, cy: 24.0, width: 64, height: 48 };

    #[test]
    fn a_tilted_plane_renders_its_exact_depth_and_back_projects_onto_itself() {
        // the plane z = 2 + 0.5 x, as two triangles covering the view
        let plane = |x: f64, y: f64| [x, y, 2.0 + 0.5 * x];
        let v = vec![plane(-1.0, -1.0), plane(1.0, -1.0), plane(1.0, 1.0), plane(-1.0, 1.0)];
        let img = render_depth(&v, &[[0, 1, 2], [0, 2, 3]], &CAMERA);
        assert!(img.covered() > 1000);
        for p in img.back_project(&CAMERA) {
            assert!((p[2] - (2.0 + 0.5 * p[0])).abs() < 1e-9, "{p:?}");
        }
    }

    #[test]
    fn the_nearer_surface_wins_and_empty_pixels_stay_infinite() {
        let square = |z: f64, r: f64| vec![[-r, -r, z], [r, -r, z], [r, r, z], [-r, r, z]];
        let mut v = square(3.0, 1.0);
        v.extend(square(2.0, 0.2));
        let t = [[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]];
        let img = render_depth(&v, &t, &CAMERA);
        let at = |u: usize, r: usize| img.depth[r * 64 + u];
        assert_eq!(at(32, 24), 2.0);
        assert_eq!(at(32 + 10, 24), 3.0); // 10 px right: outside the small square
        assert!(img.triangle[24 * 64 + 32] >= 2, "the small square's triangle is seen");
        assert!(img.triangle[24 * 64 + 42] < 2);
        assert_eq!(img.triangle[0], NO_TRIANGLE);
        assert!(at(0, 0).is_infinite());
        // behind the camera: nothing
        let behind: Vec<V3> = v.iter().map(|p| [p[0], p[1], -p[2]]).collect();
        assert_eq!(render_depth(&behind, &t, &CAMERA).covered(), 0);
    }
}

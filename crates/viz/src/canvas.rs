//! RGBA canvas with a world->pixel view: rasters, polygons, anti-aliased polylines with alpha,
//! circles, boxes, text; PNG and GIF output.

use std::path::Path;

use motionkit_geometry::{OrientedBox, P2, Polygon, Raster};

/// An sRGB colour.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Rgb(pub u8, pub u8, pub u8);

/// Tableau 10: the first ten colours of [`palette`].
const TABLEAU: [Rgb; 10] = [
    Rgb(31, 119, 180),
    Rgb(255, 127, 14),
    Rgb(44, 160, 44),
    Rgb(214, 39, 40),
    Rgb(148, 103, 189),
    Rgb(140, 86, 75),
    Rgb(227, 119, 194),
    Rgb(127, 127, 127),
    Rgb(188, 189, 34),
    Rgb(23, 190, 207),
];

/// Colours of [`palette`] chosen by farthest-point sampling.
const CHOSEN: usize = 128;

/// Distinguishable colours for any number of items (a crowd of 50 pedestrians gets 50): Tableau
/// 10 first, then each next colour the one of a grid of saturated, not too light hues that is
/// farthest from every colour before it; beyond 128, hues stepped by the golden angle.
pub fn palette(i: usize) -> Rgb {
    static TABLE: std::sync::OnceLock<Vec<Rgb>> = std::sync::OnceLock::new();
    let table = TABLE.get_or_init(|| {
        let mut candidates = vec![];
        for h in 0..48 {
            for (sat, val) in [(0.9, 0.85), (0.6, 0.75), (0.9, 0.55), (0.5, 0.5), (0.7, 0.95)] {
                candidates.push(hsv(h as f64 * 7.5, sat, val));
            }
        }
        let d2 = |a: Rgb, b: Rgb| {
            let d = |x: u8, y: u8| (x as i32 - y as i32).pow(2);
            d(a.0, b.0) + d(a.1, b.1) + d(a.2, b.2)
        };
        let mut table = TABLEAU.to_vec();
        let mut nearest: Vec<i32> =
            candidates.iter().map(|&c| table.iter().map(|&t| d2(c, t)).min().unwrap()).collect();
        while table.len() < CHOSEN {
            let (k, _) = nearest.iter().enumerate().max_by_key(|(_, d)| **d).expect("candidates");
            let next = candidates[k];
            table.push(next);
            for (n, &c) in nearest.iter_mut().zip(&candidates) {
                *n = (*n).min(d2(c, next));
            }
        }
        table
    });
    match table.get(i) {
        Some(&c) => c,
        None => hsv((i as f64 * 137.507_764) % 360.0, [0.85, 0.55][i % 2], [0.8, 0.6][i / 2 % 2]),
    }
}

/// An HSV colour (hue in degrees, saturation and value in 0..1) as sRGB.
pub fn hsv(hue: f64, sat: f64, val: f64) -> Rgb {
    let c = val * sat;
    let h = (hue.rem_euclid(360.0)) / 60.0;
    let x = c * (1.0 - (h % 2.0 - 1.0).abs());
    let (r, g, b) = match h as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = val - c;
    let byte = |v: f64| ((v + m) * 255.0).round().clamp(0.0, 255.0) as u8;
    Rgb(byte(r), byte(g), byte(b))
}

/// Maps the world rectangle `[lo, hi]` onto an image of `width x height` pixels (y up in the
/// world, down in the image), preserving aspect ratio by centring.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct View {
    pub lo: P2,
    pub hi: P2,
    pub width: usize,
    pub height: usize,
    scale: f64,
    off: P2,
}

impl View {
    pub fn new(lo: P2, hi: P2, width: usize, height: usize) -> Self {
        let sx = width as f64 / (hi[0] - lo[0]).max(1e-9);
        let sy = height as f64 / (hi[1] - lo[1]).max(1e-9);
        let scale = sx.min(sy);
        let off = [
            (width as f64 - scale * (hi[0] - lo[0])) / 2.0,
            (height as f64 - scale * (hi[1] - lo[1])) / 2.0,
        ];
        Self { lo, hi, width, height, scale, off }
    }
    /// Pixels per metre.
    pub fn scale(&self) -> f64 {
        self.scale
    }
    /// World -> continuous image coordinates (x right, y down).
    pub fn px(&self, p: P2) -> P2 {
        [
            self.off[0] + (p[0] - self.lo[0]) * self.scale,
            self.off[1] + (self.hi[1] - p[1]) * self.scale,
        ]
    }
    /// Image coordinates -> world.
    pub fn world(&self, q: P2) -> P2 {
        [
            self.lo[0] + (q[0] - self.off[0]) / self.scale,
            self.hi[1] - (q[1] - self.off[1]) / self.scale,
        ]
    }
}

/// An RGBA image being drawn on.
#[derive(Clone)]
pub struct Canvas {
    pub view: View,
    pub rgba: Vec<u8>,
}

impl Canvas {
    pub fn new(view: View, bg: Rgb) -> Self {
        let mut rgba = Vec::with_capacity(view.width * view.height * 4);
        for _ in 0..view.width * view.height {
            rgba.extend_from_slice(&[bg.0, bg.1, bg.2, 255]);
        }
        Self { view, rgba }
    }

    pub fn width(&self) -> usize {
        self.view.width
    }
    pub fn height(&self) -> usize {
        self.view.height
    }

    /// Colour at pixel `(x, y)`.
    pub fn pixel(&self, x: usize, y: usize) -> Rgb {
        let i = (y * self.view.width + x) * 4;
        Rgb(self.rgba[i], self.rgba[i + 1], self.rgba[i + 2])
    }

    /// Alpha-blend `c` into pixel `(x, y)` with opacity `a` in [0, 1].
    pub fn blend(&mut self, x: i64, y: i64, c: Rgb, a: f64) {
        if x < 0
            || y < 0
            || x as usize >= self.view.width
            || y as usize >= self.view.height
            || a <= 0.0
        {
            return;
        }
        let a = a.min(1.0);
        let i = (y as usize * self.view.width + x as usize) * 4;
        for (k, v) in [c.0, c.1, c.2].into_iter().enumerate() {
            let o = self.rgba[i + k] as f64;
            self.rgba[i + k] = (o + (v as f64 - o) * a).round() as u8;
        }
    }

    /// Draw a raster layer: each canvas pixel samples the raster at its world position;
    /// `color` maps a raster value to a colour and opacity (or nothing).
    pub fn draw_raster(&mut self, r: &Raster, color: impl Fn(u8) -> Option<(Rgb, f64)>) {
        for y in 0..self.view.height {
            for x in 0..self.view.width {
                let w = self.view.world([x as f64 + 0.5, y as f64 + 0.5]);
                if let Some((row, col)) = r.grid.cell(w)
                    && let Some((c, a)) = color(r.get(row, col))
                {
                    self.blend(x as i64, y as i64, c, a);
                }
            }
        }
    }

    /// Iterate pixels of a world-space bounding box, clipped to the image.
    fn bbox_px(&self, lo: P2, hi: P2, pad: f64) -> (i64, i64, i64, i64) {
        let a = self.view.px([lo[0], hi[1]]);
        let b = self.view.px([hi[0], lo[1]]);
        let x0 = ((a[0] - pad).floor() as i64).max(0);
        let y0 = ((a[1] - pad).floor() as i64).max(0);
        let x1 = ((b[0] + pad).ceil() as i64).min(self.view.width as i64 - 1);
        let y1 = ((b[1] + pad).ceil() as i64).min(self.view.height as i64 - 1);
        (x0, y0, x1, y1)
    }

    /// Fill a polygon (pixel centres inside, even-odd rule).
    pub fn fill_polygon(&mut self, poly: &Polygon, c: Rgb, alpha: f64) {
        if poly.points.len() < 3 {
            return;
        }
        let (lo, hi) = poly.bounds();
        let (x0, y0, x1, y1) = self.bbox_px(lo, hi, 1.0);
        for y in y0..=y1 {
            for x in x0..=x1 {
                if poly.contains(self.view.world([x as f64 + 0.5, y as f64 + 0.5])) {
                    self.blend(x, y, c, alpha);
                }
            }
        }
    }

    /// Anti-aliased polyline of `width_px` pixels; joints are not blended twice.
    pub fn polyline(&mut self, pts: &[P2], c: Rgb, width_px: f64, alpha: f64) {
        if pts.is_empty() {
            return;
        }
        let q: Vec<P2> = pts.iter().map(|&p| self.view.px(p)).collect();
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in &q {
            for k in 0..2 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let pad = width_px / 2.0 + 1.0;
        let x0 = ((lo[0] - pad).floor() as i64).max(0);
        let y0 = ((lo[1] - pad).floor() as i64).max(0);
        let x1 = ((hi[0] + pad).ceil() as i64).min(self.view.width as i64 - 1);
        let y1 = ((hi[1] + pad).ceil() as i64).min(self.view.height as i64 - 1);
        if x1 < x0 || y1 < y0 {
            return;
        }
        let bw = (x1 - x0 + 1) as usize;
        let mut cov = vec![0f32; bw * (y1 - y0 + 1) as usize];
        let segs: Vec<(P2, P2)> = if q.len() == 1 {
            vec![(q[0], q[0])]
        } else {
            q.windows(2).map(|w| (w[0], w[1])).collect()
        };
        for (a, b) in segs {
            let sx0 = ((a[0].min(b[0]) - pad).floor() as i64).max(x0);
            let sx1 = ((a[0].max(b[0]) + pad).ceil() as i64).min(x1);
            let sy0 = ((a[1].min(b[1]) - pad).floor() as i64).max(y0);
            let sy1 = ((a[1].max(b[1]) + pad).ceil() as i64).min(y1);
            for y in sy0..=sy1 {
                for x in sx0..=sx1 {
                    let d = motionkit_geometry::shapes::seg_dist(
                        [x as f64 + 0.5, y as f64 + 0.5],
                        a,
                        b,
                    );
                    let v = (width_px / 2.0 + 0.5 - d).clamp(0.0, 1.0) as f32;
                    let k = (y - y0) as usize * bw + (x - x0) as usize;
                    cov[k] = cov[k].max(v);
                }
            }
        }
        for (k, v) in cov.into_iter().enumerate() {
            if v > 0.0 {
                self.blend(x0 + (k % bw) as i64, y0 + (k / bw) as i64, c, alpha * v as f64);
            }
        }
    }

    /// Outline of a closed polygon.
    pub fn stroke_polygon(&mut self, poly: &Polygon, c: Rgb, width_px: f64, alpha: f64) {
        let mut pts = poly.points.clone();
        if let Some(&f) = pts.first() {
            pts.push(f);
        }
        self.polyline(&pts, c, width_px, alpha);
    }

    /// Disk of `radius` metres (or at least `min_px` pixels).
    pub fn circle(&mut self, center: P2, radius: f64, min_px: f64, c: Rgb, alpha: f64) {
        let r = (radius * self.view.scale).max(min_px);
        let p = self.view.px(center);
        let (x0, x1) = ((p[0] - r - 1.0).floor() as i64, (p[0] + r + 1.0).ceil() as i64);
        let (y0, y1) = ((p[1] - r - 1.0).floor() as i64, (p[1] + r + 1.0).ceil() as i64);
        for y in y0..=y1 {
            for x in x0..=x1 {
                let d = ((x as f64 + 0.5 - p[0]).powi(2) + (y as f64 + 0.5 - p[1]).powi(2)).sqrt();
                self.blend(x, y, c, alpha * (r + 0.5 - d).clamp(0.0, 1.0));
            }
        }
    }

    /// An oriented box, filled and outlined, with a tick showing its heading.
    pub fn oriented_box(&mut self, b: &OrientedBox, fill: Rgb, alpha: f64, outline: Rgb) {
        let poly = b.polygon();
        self.fill_polygon(&poly, fill, alpha);
        self.stroke_polygon(&poly, outline, 1.5, 1.0);
        let front = b.pose().apply([b.length / 2.0, 0.0]);
        self.polyline(&[[b.center[0], b.center[1]], front], outline, 1.5, 1.0);
    }

    /// 8x8 bitmap text with its top-left corner at image pixel `(x, y)`, scaled by `scale`.
    pub fn text(&mut self, x: i64, y: i64, s: &str, c: Rgb, scale: usize) {
        use font8x8::UnicodeFonts;
        let scale = scale.max(1) as i64;
        for (i, ch) in s.chars().enumerate() {
            let glyph = font8x8::BASIC_FONTS
                .get(ch)
                .or_else(|| font8x8::BASIC_FONTS.get('?'))
                .unwrap_or([0; 8]);
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 1 {
                        for dy in 0..scale {
                            for dx in 0..scale {
                                let px = x + (i as i64 * 8 + col) * scale + dx;
                                let py = y + row as i64 * scale + dy;
                                self.blend(px, py, c, 1.0);
                            }
                        }
                    }
                }
            }
        }
    }

    /// PNG-encoded bytes.
    pub fn png_bytes(&self) -> Vec<u8> {
        let mut out = Vec::new();
        let enc = image::codecs::png::PngEncoder::new(&mut out);
        image::ImageEncoder::write_image(
            enc,
            &self.rgba,
            self.view.width as u32,
            self.view.height as u32,
            image::ExtendedColorType::Rgba8,
        )
        .expect("PNG encoding of an in-memory buffer");
        out
    }

    /// Write a PNG atomically.
    pub fn save_png(&self, path: &Path) -> motionkit_base::Result<()> {
        motionkit_base::fs::write_atomic(path, &self.png_bytes())
    }
}

/// Write an animated GIF of `frames` (all of one size), `delay_cs` hundredths of a second each,
/// looping.
pub fn save_gif(path: &Path, frames: &[Canvas], delay_cs: u16) -> motionkit_base::Result<()> {
    let (w, h) =
        frames.first().map(|f| (f.view.width as u16, f.view.height as u16)).unwrap_or((1, 1));
    let mut out = Vec::new();
    {
        let mut enc = gif::Encoder::new(&mut out, w, h, &[]).map_err(gif_err)?;
        enc.set_repeat(gif::Repeat::Infinite).map_err(gif_err)?;
        for f in frames {
            let mut rgba = f.rgba.clone();
            let mut frame = gif::Frame::from_rgba_speed(w, h, &mut rgba, 10);
            frame.delay = delay_cs;
            enc.write_frame(&frame).map_err(gif_err)?;
        }
    }
    motionkit_base::fs::write_atomic(path, &out)
}

fn gif_err(e: gif::EncodingError) -> motionkit_base::Error {
    motionkit_base::Error::Encode(format!("GIF encoding: {e}"))
}

//! Pictures of point clouds: sensor-frame frames and canonical (NOCS) clouds, coloured by
//! canonical coordinate (corresponding points share a colour) or by error.

use motionkit_viz::canvas::{Canvas, Rgb, View};
use motionkit_viz::mesh3d::{Camera, Scene3d};

/// Which frame the points are in (to turn them Z-up for the renderer).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Frame {
    /// OpenCV camera frame: x right, y down, z forward.
    Sensor,
    /// NOCS: y up, z forward, in the unit cube.
    Canonical,
}

fn z_up(p: [f32; 3], frame: Frame) -> [f64; 3] {
    let [x, y, z] = p.map(f64::from);
    match frame {
        Frame::Sensor => [x, z, -y],
        Frame::Canonical => [x - 0.5, -(z - 0.5), y - 0.5],
    }
}

/// The colour of a NOCS coordinate (clamped to the unit cube).
pub fn nocs_color(c: [f32; 3]) -> Rgb {
    let u = |x: f32| (x.clamp(0.0, 1.0) * 255.0).round() as u8;
    Rgb(u(c[0]), u(c[1]), u(c[2]))
}

/// Blue (0) to red (`max` and above).
pub fn error_color(e: f32, max: f32) -> Rgb {
    let t = (e / max).clamp(0.0, 1.0);
    Rgb((255.0 * t) as u8, (80.0 * (1.0 - (2.0 * t - 1.0).abs())) as u8, (255.0 * (1.0 - t)) as u8)
}

/// Render points with colours, seen from `azimuth` degrees around their centre (or around
/// `centre` when given, so frames of a sequence share a view).
pub fn render_points(
    points: &[[f32; 3]],
    colors: &[Rgb],
    frame: Frame,
    azimuth: f64,
    centre: Option<[f64; 3]>,
    size: usize,
) -> Canvas {
    let world: Vec<[f64; 3]> = points.iter().map(|&p| z_up(p, frame)).collect();
    let target = centre.unwrap_or_else(|| mean(&world));
    let radius = world
        .iter()
        .map(|p| {
            ((p[0] - target[0]).powi(2) + (p[1] - target[1]).powi(2) + (p[2] - target[2]).powi(2))
                .sqrt()
        })
        .fold(0.05, f64::max);
    let camera =
        Camera::orbit(target, radius * 3.2, azimuth.to_radians(), 20f64.to_radians(), size, size);
    let mut scene = Scene3d::new(camera, Rgb(250, 250, 250));
    scene.points(&world, colors, if points.len() > 6000 { 0 } else { 1 });
    scene.canvas
}

/// The centre of a set of points in the renderer's frame.
pub fn centre_of(points: &[[f32; 3]], frame: Frame) -> [f64; 3] {
    mean(&points.iter().map(|&p| z_up(p, frame)).collect::<Vec<_>>())
}

fn mean(p: &[[f64; 3]]) -> [f64; 3] {
    let n = p.len().max(1) as f64;
    std::array::from_fn(|k| p.iter().map(|q| q[k]).sum::<f64>() / n)
}

/// Tile canvases into rows (each row left to right), with a caption over each row.
pub fn tile(rows: &[(String, Vec<Canvas>)]) -> Canvas {
    let cell_w = rows.iter().flat_map(|(_, r)| r.iter().map(Canvas::width)).max().unwrap_or(1);
    let cell_h = rows.iter().flat_map(|(_, r)| r.iter().map(Canvas::height)).max().unwrap_or(1);
    let cols = rows.iter().map(|(_, r)| r.len()).max().unwrap_or(1);
    let caption = 14;
    let (w, h) = (cols * cell_w, rows.len() * (cell_h + caption));
    let mut out =
        Canvas::new(View::new([0.0, 0.0], [w as f64, h as f64], w, h), Rgb(255, 255, 255));
    for (r, (title, cells)) in rows.iter().enumerate() {
        let y0 = r * (cell_h + caption);
        out.text(4, y0 as i64 + 3, title, Rgb(20, 20, 20), 1);
        for (c, cell) in cells.iter().enumerate() {
            for y in 0..cell.height() {
                for x in 0..cell.width() {
                    out.blend(
                        (c * cell_w + x) as i64,
                        (y0 + caption + y) as i64,
                        cell.pixel(x, y),
                        1.0,
                    );
                }
            }
        }
    }
    out
}

//! Line charts of a few series (trade-off curves, sweeps): axes with ticks, one coloured
//! polyline with point markers per series, a legend and axis labels.

use motionkit_geometry::P2;

use crate::canvas::{Canvas, Rgb, View, palette};

/// One curve: its name in the legend and its points in data units.
#[derive(Clone, Debug)]
pub struct Series {
    pub name: String,
    pub points: Vec<P2>,
    /// A label beside each point (empty: none).
    pub labels: Vec<String>,
}

/// Labels of a chart.
#[derive(Clone, Debug)]
pub struct ChartLabels {
    pub title: String,
    pub x: String,
    pub y: String,
}

const MARGIN: [f64; 4] = [70.0, 20.0, 40.0, 50.0]; // left, right, top, bottom (px)
const TICKS: usize = 5;

/// Draw `series` on a `width x height` chart; the axes span the data (with 5 % padding).
pub fn line_chart(series: &[Series], labels: &ChartLabels, width: usize, height: usize) -> Canvas {
    let pts = series
        .iter()
        .flat_map(|s| s.points.iter())
        .filter(|p| p[0].is_finite() && p[1].is_finite());
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    for p in pts {
        lo = [lo[0].min(p[0]), lo[1].min(p[1])];
        hi = [hi[0].max(p[0]), hi[1].max(p[1])];
    }
    if lo[0] > hi[0] {
        (lo, hi) = ([0.0, 0.0], [1.0, 1.0]);
    }
    for k in 0..2 {
        let pad = ((hi[k] - lo[k]) * 0.05).max(1e-6);
        lo[k] -= pad;
        hi[k] += pad;
    }
    let view = View::new([0.0, 0.0], [width as f64, height as f64], width, height);
    let mut c = Canvas::new(view, Rgb(255, 255, 255));
    let plot = [MARGIN[0], MARGIN[3], width as f64 - MARGIN[1], height as f64 - MARGIN[2]];
    // data -> canvas world coordinates (the view is 1:1 with pixels, y up)
    let map = |p: P2| {
        [
            plot[0] + (p[0] - lo[0]) / (hi[0] - lo[0]) * (plot[2] - plot[0]),
            plot[1] + (p[1] - lo[1]) / (hi[1] - lo[1]) * (plot[3] - plot[1]),
        ]
    };
    let axis = Rgb(60, 60, 60);
    c.polyline(&[[plot[0], plot[3]], [plot[0], plot[1]], [plot[2], plot[1]]], axis, 1.5, 1.0);
    for i in 0..=TICKS {
        let f = i as f64 / TICKS as f64;
        let (xv, yv) = (lo[0] + f * (hi[0] - lo[0]), lo[1] + f * (hi[1] - lo[1]));
        let px = map([xv, lo[1]]);
        let py = map([lo[0], yv]);
        c.polyline(&[[px[0], plot[1]], [px[0], plot[1] - 5.0]], axis, 1.0, 1.0);
        c.polyline(&[[plot[0], py[1]], [plot[0] - 5.0, py[1]]], axis, 1.0, 1.0);
        let xi = c.view.px([px[0], plot[1] - 8.0]);
        let yi = c.view.px([4.0, py[1]]);
        c.text(xi[0] as i64 - 16, xi[1] as i64, &tick(xv), axis, 1);
        c.text(yi[0] as i64, yi[1] as i64 - 4, &tick(yv), axis, 1);
    }
    for (k, s) in series.iter().enumerate() {
        let col = palette(k);
        let line: Vec<P2> = s.points.iter().map(|&p| map(p)).collect();
        c.polyline(&line, col, 2.0, 1.0);
        for (i, &p) in line.iter().enumerate() {
            c.circle(p, 3.5, 3.5, col, 1.0);
            if let Some(l) = s.labels.get(i) {
                let at = c.view.px([p[0] + 5.0, p[1] + 4.0]);
                c.text(at[0] as i64, at[1] as i64, l, col, 1);
            }
        }
        let at = c.view.px([plot[2] - 150.0, plot[3] - 14.0 * (k as f64 + 1.0)]);
        c.text(at[0] as i64, at[1] as i64, &s.name, col, 1);
    }
    let t = c.view.px([plot[0], height as f64 - 10.0]);
    let scale = if 16.0 * labels.title.len() as f64 <= width as f64 - plot[0] { 2 } else { 1 };
    c.text(t[0] as i64, t[1] as i64 - 4 * (scale as i64 - 1), &labels.title, Rgb(0, 0, 0), scale);
    let xl = c.view.px([(plot[0] + plot[2]) / 2.0 - 4.0 * labels.x.len() as f64, 14.0]);
    c.text(xl[0] as i64, xl[1] as i64, &labels.x, axis, 1);
    let yl = c.view.px([4.0, plot[3] + 20.0]);
    c.text(yl[0] as i64, yl[1] as i64, &labels.y, axis, 1);
    c
}

fn tick(v: f64) -> String {
    if v.abs() >= 100.0 {
        format!("{v:.0}")
    } else if v.abs() >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn series_are_drawn_in_their_colours() {
        let s = vec![
            Series { name: "a".into(), points: vec![[0.0, 0.0], [1.0, 1.0]], labels: vec![] },
            Series { name: "b".into(), points: vec![[0.0, 1.0], [1.0, 0.0]], labels: vec![] },
        ];
        let labels = ChartLabels { title: "t".into(), x: "x".into(), y: "y".into() };
        let c = line_chart(&s, &labels, 320, 240);
        let count = |col: Rgb| {
            (0..240)
                .flat_map(|y| (0..320).map(move |x| (x, y)))
                .filter(|&(x, y)| c.pixel(x, y) == col)
                .count()
        };
        assert!(count(palette(0)) > 50 && count(palette(1)) > 50);
    }
}

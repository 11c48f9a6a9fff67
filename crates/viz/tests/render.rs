//! Rendering tests: decode the written PNG/GIF and check size and that drawn pixels are where they
//! should be.

use motionkit_geometry::{Grid, OrientedBox, Polygon, Raster};
use motionkit_viz::{Canvas, Rgb, View, html::Page, save_gif};

const BG: Rgb = Rgb(255, 255, 255);
const RED: Rgb = Rgb(220, 0, 0);
const BLUE: Rgb = Rgb(0, 0, 230);

fn scene() -> Canvas {
    // world [-10, 10]^2 on 200x200 px: 10 px per metre, world (0,0) at pixel (100, 100)
    let mut c = Canvas::new(View::new([-10.0, -10.0], [10.0, 10.0], 200, 200), BG);
    let g = Grid::covering([-10.0, -10.0], [10.0, 10.0], 1.0);
    let mut r = Raster::new(g, 0);
    r.fill_polygon(
        &Polygon::new(vec![[-10.0, -10.0], [-5.0, -10.0], [-5.0, -5.0], [-10.0, -5.0]]),
        1,
    );
    c.draw_raster(&r, |v| (v == 1).then_some((Rgb(0, 0, 0), 1.0)));
    c.fill_polygon(&Polygon::new(vec![[2.0, 2.0], [6.0, 2.0], [6.0, 6.0], [2.0, 6.0]]), RED, 1.0);
    c.polyline(&[[-8.0, 0.0], [8.0, 0.0]], BLUE, 3.0, 1.0);
    c.polyline(&[[-8.0, -2.0], [8.0, -2.0]], BLUE, 3.0, 0.3);
    c.oriented_box(
        &OrientedBox::new([-5.0, 5.0], 0.0, 4.0, 2.0),
        Rgb(0, 160, 0),
        1.0,
        Rgb(0, 80, 0),
    );
    c.text(2, 2, "TRACE", RED, 2);
    c
}

#[test]
fn png_pixels_land_where_drawn() {
    let dir = motionkit_base::fs::ScratchPath::new("mk-viz");
    let path = dir.join("scene.png");
    scene().save_png(&path).unwrap();
    let img = image::open(&path).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (200, 200));
    let at = |x: u32, y: u32| img.get_pixel(x, y).0;
    // red square: world (4, 4) -> pixel (140, 60)
    assert_eq!(at(140, 60), [220, 0, 0]);
    // opaque blue line along world y = 0 -> row 100
    assert_eq!(at(100, 100), [0, 0, 230]);
    // faint line: blended 30% over white
    let f = at(100, 120);
    assert!(f[0] > 150 && f[0] < 200 && f[2] > 230, "faint line {f:?}");
    // raster obstacle bottom-left: world (-8, -8) -> pixel (20, 180)
    assert_eq!(at(20, 180), [0, 0, 0]);
    // box interior green
    assert_eq!(at(50, 45), [0, 160, 0]);
    // empty space stays background
    assert_eq!(at(150, 170), [255, 255, 255]);
    // text drew something red in the top-left corner
    let red_text = (2..80)
        .flat_map(|x| (2..18).map(move |y| (x, y)))
        .filter(|&(x, y)| at(x, y) == [220, 0, 0])
        .count();
    assert!(red_text > 30, "text pixels {red_text}");
}

#[test]
fn gif_has_every_frame_at_size() {
    let dir = motionkit_base::fs::ScratchPath::new("mk-viz-gif");
    let path = dir.join("anim.gif");
    let frames: Vec<Canvas> = (0..4)
        .map(|i| {
            let mut c = Canvas::new(View::new([-10.0, -10.0], [10.0, 10.0], 80, 60), BG);
            c.circle([-6.0 + 4.0 * i as f64, 0.0], 1.0, 2.0, RED, 1.0);
            c
        })
        .collect();
    save_gif(&path, &frames, 10).unwrap();
    let mut opts = gif::DecodeOptions::new();
    opts.set_color_output(gif::ColorOutput::RGBA);
    let mut dec = opts.read_info(std::fs::File::open(&path).unwrap()).unwrap();
    assert_eq!((dec.width(), dec.height()), (80, 60));
    let mut n = 0;
    while let Some(f) = dec.read_next_frame().unwrap() {
        // the disc centre of frame i: world x = -6 + 4i -> pixel x = 40 + 3*(-6+4i) (3 px/m), y =
        // 30
        let cx = (40.0 + 3.0 * (-6.0 + 4.0 * n as f64)) as usize;
        let fw = f.width as usize;
        let (ox, oy) = (f.left as usize, f.top as usize);
        if cx >= ox && 30 >= oy && cx - ox < fw && 30 - oy < f.height as usize {
            let i = ((30 - oy) * fw + (cx - ox)) * 4;
            let px = &f.buffer[i..i + 3];
            assert!(px[0] > 180 && px[1] < 80, "frame {n} disc pixel {px:?}");
        } else {
            panic!("frame {n} does not cover the disc");
        }
        n += 1;
    }
    assert_eq!(n, 4);
}

#[test]
fn html_page_escapes_and_links() {
    let mut p = Page::new("Table <5.1>");
    p.table(&["a".into(), "b".into()], &[vec!["1".into(), "x<y".into()]]);
    p.image_grid(&[("img/s0.png".into(), "scene 0".into())], 200);
    let s = p.render();
    assert!(
        s.contains("Table &lt;5.1&gt;") && s.contains("x&lt;y") && s.contains("src=\"img/s0.png\"")
    );
}

#[test]
fn the_palette_never_repeats_and_keeps_colours_apart() {
    use motionkit_viz::palette;
    let colours: Vec<_> = (0..60).map(palette).collect();
    let dist = |a: motionkit_viz::Rgb, b: motionkit_viz::Rgb| {
        let d = |x: u8, y: u8| (x as f64 - y as f64).powi(2);
        (d(a.0, b.0) + d(a.1, b.1) + d(a.2, b.2)).sqrt()
    };
    for i in 0..colours.len() {
        for j in i + 1..colours.len() {
            assert_ne!(colours[i], colours[j], "colours {i} and {j} repeat");
        }
    }
    // a crowd of 30: every pair of colours visibly different
    let worst = (0..30)
        .flat_map(|i| (i + 1..30).map(move |j| (i, j)))
        .map(|(i, j)| dist(colours[i], colours[j]))
        .fold(f64::MAX, f64::min);
    assert!(worst > 20.0, "two of the first 30 colours are {worst:.1} apart");
    // the first ten are Tableau 10, as before
    assert_eq!(palette(0), motionkit_viz::Rgb(31, 119, 180));
    assert_eq!(motionkit_viz::canvas::hsv(0.0, 1.0, 1.0), motionkit_viz::Rgb(255, 0, 0));
}

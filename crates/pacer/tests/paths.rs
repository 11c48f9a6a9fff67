//! Path files: JSON and CSV read to the same path; bad files are one-line errors naming the
//! file and the field.

use motionkit_base::fs::ScratchPath;
use motionkit_pacer::follow::read_path;

fn path_error(name: &str, text: &str) -> String {
    let f = ScratchPath::file("pacer-path", name, text.as_bytes()).unwrap();
    let e = read_path(f.path()).unwrap_err().to_string();
    assert!(e.contains(name), "{e}");
    assert!(!e.contains('\n'), "{e}");
    e
}

#[test]
fn json_and_csv_paths_read_the_same_points() {
    let j = ScratchPath::file(
        "pacer-path",
        "p.json",
        br#"{"dt": 0.5, "points": [[0, 0], [0.5, 0.25], [1, 0.5]]}"#,
    )
    .unwrap();
    let c = ScratchPath::file("pacer-path", "p.csv", b"t,x,y\n0,0,0\n0.5,0.5,0.25\n1.0,1,0.5\n")
        .unwrap();
    let (a, b) = (read_path(j.path()).unwrap(), read_path(c.path()).unwrap());
    assert_eq!(a, b);
    assert_eq!(a.at(0.75), [0.75, 0.375]);
}

#[test]
fn bad_paths_name_the_file_and_field() {
    assert!(
        path_error("nan.json", r#"{"dt": 0.1, "points": [[0, 0], [NaN, 1]]}"#).contains("nan.json")
    );
    let e = path_error("nan.csv", "t,x,y\n0,0,0\n0.1,nan,0\n");
    assert!(e.contains("points[1]"), "{e}");
    let e = path_error("one.json", r#"{"dt": 0.1, "points": [[0, 0]]}"#);
    assert!(e.contains("points") && e.contains("at least 2"), "{e}");
    let e = path_error("fast.json", r#"{"dt": 0.1, "points": [[0, 0], [5, 0]]}"#);
    assert!(e.contains("points[1]") && e.contains("50.0 m/s"), "{e}");
    let e = path_error("extra.json", r#"{"dt": 0.1, "points": [[0, 0], [0.1, 0]], "speed": 3}"#);
    assert!(e.contains("unknown field") && e.contains("speed"), "{e}");
    let e = path_error("dt.json", r#"{"dt": 0, "points": [[0, 0], [0.1, 0]]}"#);
    assert!(e.contains("dt"), "{e}");
    let e = path_error("uneven.csv", "t,x,y\n0,0,0\n0.1,0,0\n0.3,0,0\n");
    assert!(e.contains("line 4") && e.contains("evenly"), "{e}");
}

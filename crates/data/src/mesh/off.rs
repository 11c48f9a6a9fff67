//! OFF (Object File Format, as in ModelNet and Princeton's benchmark): `OFF`, the counts
//! `V F E`, V vertex lines and F polygon lines `n i0 .. i(n-1)` (trailing colours ignored).
//! `#` starts a comment. ModelNet's variant with the counts on the `OFF` line is accepted.

use std::path::Path;

use motionkit_base::{Error, Result};

use super::TriangleMesh;

/// Read an OFF file.
pub fn read_off(path: &Path) -> Result<TriangleMesh> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, "read", e))?;
    read_off_text(&String::from_utf8_lossy(&bytes), &path.display().to_string())
}

/// Parse OFF text; `at` names the source in errors.
pub fn read_off_text(text: &str, at: &str) -> Result<TriangleMesh> {
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.split('#').next().unwrap_or("").trim()))
        .filter(|(_, l)| !l.is_empty());
    let (first_no, first) = lines.next().ok_or_else(|| Error::invalid(at, "empty file"))?;
    let counts_inline = first.strip_prefix("OFF").ok_or_else(|| {
        Error::invalid(format!("{at}:{first_no}"), "not an OFF file (no 'OFF' header)")
    })?;
    let (counts_no, counts) = if counts_inline.trim().is_empty() {
        lines.next().ok_or_else(|| Error::invalid(at, "the file ends before the counts line"))?
    } else {
        (first_no, counts_inline.trim())
    };
    let counts: Vec<usize> = counts.split_whitespace().filter_map(|w| w.parse().ok()).collect();
    let [nv, nf, ..] = counts[..] else {
        return Err(Error::invalid(format!("{at}:{counts_no}"), "expected the counts 'V F E'"));
    };
    let mut mesh = TriangleMesh::default();
    for _ in 0..nv {
        let (no, line) = lines.next().ok_or_else(|| {
            Error::invalid(at, format!("the file ends before its {nv} vertices are read"))
        })?;
        let c: Vec<f32> = line.split_whitespace().take(3).filter_map(|w| w.parse().ok()).collect();
        if c.len() < 3 || !c.iter().all(|x| x.is_finite()) {
            return Err(Error::invalid(
                format!("{at}:{no}"),
                "a vertex needs three finite numbers",
            ));
        }
        mesh.vertices.push([c[0], c[1], c[2]]);
    }
    for _ in 0..nf {
        let (no, line) = lines.next().ok_or_else(|| {
            Error::invalid(at, format!("the file ends before its {nf} faces are read"))
        })?;
        let here = format!("{at}:{no}");
        let w: Vec<usize> = line.split_whitespace().map_while(|w| w.parse().ok()).collect();
        let n = *w.first().ok_or_else(|| Error::invalid(&here, "a face needs a vertex count"))?;
        if n < 3 || w.len() < n + 1 {
            return Err(Error::invalid(
                here,
                format!("a face of {n} vertices needs {n} indices (3 or more)"),
            ));
        }
        for j in 1..n - 1 {
            mesh.triangles.push([w[1], w[1 + j], w[2 + j]].map(|i| i as u32));
        }
    }
    super::check_indices(&mesh, at)?;
    Ok(mesh)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn off_reads_quads_and_the_modelnet_header() {
        let m = read_off_text(
            "OFF\n# a square\n4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3 255 0 0\n",
            "a.off",
        )
        .unwrap();
        assert_eq!(m.triangles, vec![[0, 1, 2], [0, 2, 3]]);
        let m = read_off_text("OFF3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n", "b.off").unwrap();
        assert_eq!(m.vertices.len(), 3);
        let err = |t: &str| read_off_text(t, "c.off").unwrap_err().to_string();
        assert!(err("ply\n").contains("not an OFF file"));
        assert!(err("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n").contains("indexes past"));
        assert!(err("OFF\n3 1 0\n0 0 0\n").contains("before its 3 vertices"));
    }
}

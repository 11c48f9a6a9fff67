//! NumPy `.npz` archives (a zip of `.npy` arrays): read (stored or deflated members, as
//! `np.savez` and `np.savez_compressed` write them) and write (stored, like `np.savez`).
//! Supported dtypes: little-endian `f4`, `f8`, `i4`, `i8`, `u1`, `b1`, and unicode/byte strings
//! (`<U`, `|S`) for fields such as AMASS's `gender`.

use std::collections::BTreeMap;
use std::path::Path;

use motionkit_base::{Error, Result};

/// One array: shape and values.
#[derive(Clone, Debug, PartialEq)]
pub enum NpyData {
    F64(Vec<f64>),
    /// Written as `<f4` (read back as `F64`).
    F32(Vec<f32>),
    I64(Vec<i64>),
    /// Written as `|u1` (read back as `I64`).
    U8(Vec<u8>),
    Bool(Vec<bool>),
    Str(Vec<String>),
}

#[derive(Clone, Debug, PartialEq)]
pub struct Npy {
    pub shape: Vec<usize>,
    pub data: NpyData,
}

impl Npy {
    pub fn f64(shape: Vec<usize>, values: Vec<f64>) -> Npy {
        assert_eq!(shape.iter().product::<usize>(), values.len(), "npy: shape/value count");
        Npy { shape, data: NpyData::F64(values) }
    }
    /// An array stored as float32 (half the size; about 7 significant digits).
    pub fn f32(shape: Vec<usize>, values: &[f64]) -> Npy {
        assert_eq!(shape.iter().product::<usize>(), values.len(), "npy: shape/value count");
        Npy { shape, data: NpyData::F32(values.iter().map(|v| *v as f32).collect()) }
    }
    pub fn i64(shape: Vec<usize>, values: Vec<i64>) -> Npy {
        assert_eq!(shape.iter().product::<usize>(), values.len(), "npy: shape/value count");
        Npy { shape, data: NpyData::I64(values) }
    }
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Numeric values as `f64` (integers and booleans converted), `None` for strings.
    pub fn as_f64(&self) -> Option<Vec<f64>> {
        match &self.data {
            NpyData::F64(v) => Some(v.clone()),
            NpyData::F32(v) => Some(v.iter().map(|x| *x as f64).collect()),
            NpyData::I64(v) => Some(v.iter().map(|x| *x as f64).collect()),
            NpyData::U8(v) => Some(v.iter().map(|x| *x as f64).collect()),
            NpyData::Bool(v) => Some(v.iter().map(|x| *x as u8 as f64).collect()),
            NpyData::Str(_) => None,
        }
    }
}

/// A whole archive: member name (without `.npy`) -> array.
pub type Npz = BTreeMap<String, Npy>;

fn bad(path: &Path, what: impl std::fmt::Display) -> Error {
    Error::invalid(path.display(), what)
}

/// Read every array of an `.npz` file.
pub fn read_npz(path: &Path) -> Result<Npz> {
    let mut out = Npz::new();
    for (name, data) in crate::zip::ZipArchive::open(path)?.read_all()? {
        let key = name.strip_suffix(".npy").unwrap_or(&name).to_string();
        let arr = parse_npy(&data).map_err(|m| bad(path, format!("array '{key}': {m}")))?;
        out.insert(key, arr);
    }
    Ok(out)
}

/// Read one `.npy` file.
pub fn read_npy(path: &Path) -> Result<Npy> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, "read", e))?;
    parse_npy(&bytes).map_err(|m| bad(path, m))
}

/// Write arrays as an uncompressed `.npz` (atomically; `f64` stored as `<f8`, `i64` as `<i8`).
pub fn write_npz(path: &Path, arrays: &Npz) -> Result<()> {
    let members: Vec<(String, Vec<u8>)> =
        arrays.iter().map(|(k, a)| (format!("{k}.npy"), npy_bytes(a))).collect();
    motionkit_base::fs::write_atomic(path, &zip_stored(&members))
}

fn npy_bytes(a: &Npy) -> Vec<u8> {
    let (descr, body): (String, Vec<u8>) = match &a.data {
        NpyData::F64(v) => ("<f8".into(), v.iter().flat_map(|x| x.to_le_bytes()).collect()),
        NpyData::F32(v) => ("<f4".into(), v.iter().flat_map(|x| x.to_le_bytes()).collect()),
        NpyData::I64(v) => ("<i8".into(), v.iter().flat_map(|x| x.to_le_bytes()).collect()),
        NpyData::U8(v) => ("|u1".into(), v.clone()),
        NpyData::Bool(v) => ("|b1".into(), v.iter().map(|x| *x as u8).collect()),
        NpyData::Str(v) => {
            let width = v.iter().map(|s| s.chars().count()).max().unwrap_or(1).max(1);
            let mut b = Vec::new();
            for s in v {
                let mut chars: Vec<u32> = s.chars().map(|c| c as u32).collect();
                chars.resize(width, 0);
                b.extend(chars.iter().flat_map(|c| c.to_le_bytes()));
            }
            (format!("<U{width}"), b)
        }
    };
    let shape = match a.shape.len() {
        0 => "()".to_string(),
        1 => format!("({},)", a.shape[0]),
        _ => format!("({})", a.shape.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", ")),
    };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - total % 64) % 64));
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend((header.len() as u16).to_le_bytes());
    out.extend(header.as_bytes());
    out.extend(body);
    out
}

/// Value of `'key': value` in a `.npy` header dict (up to the next top-level comma).
fn header_field<'a>(header: &'a str, key: &str) -> std::result::Result<&'a str, String> {
    let at = header.find(&format!("'{key}'")).ok_or(format!("header lacks '{key}'"))?;
    let rest = header[at + key.len() + 2..]
        .trim_start()
        .strip_prefix(':')
        .ok_or("malformed header")?
        .trim_start();
    if rest.starts_with('(') {
        let end = rest.find(')').ok_or("malformed shape")?;
        return Ok(&rest[..=end]);
    }
    let end = rest.find([',', '}']).unwrap_or(rest.len());
    Ok(rest[..end].trim())
}

fn parse_npy(b: &[u8]) -> std::result::Result<Npy, String> {
    if b.len() < 10 || &b[..6] != b"\x93NUMPY" {
        return Err("not a .npy array (bad magic)".into());
    }
    let (hlen, start) = match b[6] {
        1 => (u16::from_le_bytes([b[8], b[9]]) as usize, 10),
        2 | 3 => {
            if b.len() < 12 {
                return Err("truncated header".into());
            }
            (u32::from_le_bytes([b[8], b[9], b[10], b[11]]) as usize, 12)
        }
        v => return Err(format!("unsupported .npy version {v}")),
    };
    let header = std::str::from_utf8(b.get(start..start + hlen).ok_or("truncated header")?)
        .map_err(|_| "header is not text")?;
    let descr = header_field(header, "descr")?.trim_matches(['\'', '"']).to_string();
    let fortran = header_field(header, "fortran_order")? == "True";
    let shape_text = header_field(header, "shape")?;
    let shape: Vec<usize> = shape_text
        .trim_matches(['(', ')'])
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| format!("bad shape {shape_text}")))
        .collect::<std::result::Result<_, _>>()?;
    if fortran && shape.len() > 1 {
        return Err(
            "Fortran-ordered arrays are not supported (save with np.ascontiguousarray)".into()
        );
    }
    let n: usize = shape.iter().product();
    let body = &b[start + hlen..];
    let need = |size: usize| -> std::result::Result<&[u8], String> {
        body.get(..n * size)
            .ok_or(format!("data truncated: {} bytes for {n} values of {size} bytes", body.len()))
    };
    let data = match descr.as_str() {
        "<f8" => NpyData::F64(
            need(8)?.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect(),
        ),
        "<f4" => NpyData::F64(
            need(4)?
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64)
                .collect(),
        ),
        "<i8" => NpyData::I64(
            need(8)?.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap())).collect(),
        ),
        "<i4" => NpyData::I64(
            need(4)?
                .chunks_exact(4)
                .map(|c| i32::from_le_bytes(c.try_into().unwrap()) as i64)
                .collect(),
        ),
        "|u1" => NpyData::I64(need(1)?.iter().map(|x| *x as i64).collect()),
        "|b1" => NpyData::Bool(need(1)?.iter().map(|x| *x != 0).collect()),
        d if d.starts_with("<U") => {
            let w: usize = d[2..].parse().map_err(|_| format!("bad dtype {d}"))?;
            let raw = need(4 * w)?;
            NpyData::Str(
                raw.chunks_exact(4 * w)
                    .map(|s| {
                        s.chunks_exact(4)
                            .map(|c| u32::from_le_bytes(c.try_into().unwrap()))
                            .take_while(|c| *c != 0)
                            .filter_map(char::from_u32)
                            .collect()
                    })
                    .collect(),
            )
        }
        d if d.starts_with("|S") => {
            let w: usize = d[2..].parse().map_err(|_| format!("bad dtype {d}"))?;
            let raw = need(w)?;
            NpyData::Str(
                raw.chunks_exact(w.max(1))
                    .map(|s| {
                        String::from_utf8_lossy(
                            &s[..s.iter().position(|c| *c == 0).unwrap_or(s.len())],
                        )
                        .into_owned()
                    })
                    .collect(),
            )
        }
        d => {
            return Err(format!(
                "unsupported dtype '{d}' (expected <f8, <f4, <i8, <i4, |u1, |b1, <U or |S)"
            ));
        }
    };
    Ok(Npy { shape, data })
}

/// An uncompressed zip archive of `members`.
fn zip_stored(members: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut central = Vec::new();
    for (name, data) in members {
        let crc = crc32fast::hash(data);
        let offset = out.len() as u32;
        let header = |sig: u32, central: bool| {
            let mut h = sig.to_le_bytes().to_vec();
            if central {
                h.extend(20u16.to_le_bytes());
            }
            h.extend(20u16.to_le_bytes()); // version needed
            h.extend(0u16.to_le_bytes()); // flags
            h.extend(0u16.to_le_bytes()); // stored
            h.extend(0u16.to_le_bytes()); // time
            h.extend(0x21u16.to_le_bytes()); // date 1980-01-01
            h.extend(crc.to_le_bytes());
            h.extend((data.len() as u32).to_le_bytes());
            h.extend((data.len() as u32).to_le_bytes());
            h.extend((name.len() as u16).to_le_bytes());
            h.extend(0u16.to_le_bytes()); // extra
            h
        };
        out.extend(header(0x0403_4b50, false));
        out.extend(name.as_bytes());
        out.extend(data);
        let mut c = header(0x0201_4b50, true);
        c.extend([0u8; 8]); // comment len, disk, internal attrs, external attrs (first 2)
        c.extend([0u8; 2]);
        c.extend(offset.to_le_bytes());
        c.extend(name.as_bytes());
        central.extend(c);
    }
    let cd_offset = out.len() as u32;
    let cd_size = central.len() as u32;
    out.extend(central);
    out.extend(0x0605_4b50u32.to_le_bytes());
    out.extend([0u8; 4]);
    out.extend((members.len() as u16).to_le_bytes());
    out.extend((members.len() as u16).to_le_bytes());
    out.extend(cd_size.to_le_bytes());
    out.extend(cd_offset.to_le_bytes());
    out.extend(0u16.to_le_bytes());
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn npz_round_trips_and_reports_corruption() {
        let dir = motionkit_base::fs::ScratchPath::new("motionkit-npz");
        let path = dir.join("a.npz");
        let mut a = Npz::new();
        a.insert("poses".into(), Npy::f64(vec![2, 3], vec![0.5, -1.0, 2.0, 3.0, 4.0, 1e-300]));
        a.insert("n".into(), Npy::i64(vec![], vec![7]));
        a.insert("half".into(), Npy::f32(vec![2], &[0.25, -3.5]));
        a.insert("gender".into(), Npy { shape: vec![], data: NpyData::Str(vec!["female".into()]) });
        write_npz(&path, &a).unwrap();
        let back = read_npz(&path).unwrap();
        assert_eq!(back["half"].as_f64().unwrap(), vec![0.25, -3.5]);
        assert_eq!(back["poses"], a["poses"]);
        assert_eq!(back["gender"], a["gender"]);
        let mut bytes = std::fs::read(&path).unwrap();
        let at = bytes.windows(5).position(|w| w == b"NUMPY").unwrap() + 200;
        let last = bytes.len() - 30;
        bytes[at.min(last)] ^= 0xff;
        std::fs::write(&path, &bytes).unwrap();
        let err = read_npz(&path).unwrap_err().to_string();
        assert!(err.contains("a.npz"), "{err}");
    }

    #[test]
    fn reads_a_deflated_member() {
        let npy = npy_bytes(&Npy::f64(vec![3], vec![1.0, 2.0, 3.0]));
        let deflated = miniz_oxide::deflate::compress_to_vec(&npy, 6);
        // a stored archive, then patch method, sizes and data to the deflated member
        let mut z = zip_stored(&[("x.npy".to_string(), deflated.clone())]);
        let crc = crc32fast::hash(&npy).to_le_bytes();
        for sig in [[0x50u8, 0x4b, 0x03, 0x04], [0x50, 0x4b, 0x01, 0x02]] {
            let at = z.windows(4).position(|w| w == sig).unwrap();
            let base = if sig[2] == 3 { at + 8 } else { at + 10 };
            z[base] = 8;
            let crc_at = base + 6;
            z[crc_at..crc_at + 4].copy_from_slice(&crc);
            z[crc_at + 8..crc_at + 12].copy_from_slice(&(npy.len() as u32).to_le_bytes());
        }
        let m = crate::zip::ZipArchive::from_bytes(z, "x.npz").unwrap().read("x.npy").unwrap();
        assert_eq!(parse_npy(&m).unwrap().as_f64().unwrap(), vec![1.0, 2.0, 3.0]);
    }
}

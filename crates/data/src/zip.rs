//! Reading zip archives (stored or deflated members, CRC-checked): NumPy's `.npz` and Sweet
//! Home 3D's `.sh3f` furniture catalogs. Members are found through the central directory and
//! inflated one at a time, so a 200 MB catalog is not unpacked to read one model.

use std::path::Path;

use motionkit_base::{Error, Result};

/// One member as the central directory lists it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ZipEntry {
    pub name: String,
    method: usize,
    crc: u32,
    compressed_size: usize,
    local_header: usize,
}

/// An archive held in memory.
pub struct ZipArchive {
    bytes: Vec<u8>,
    entries: Vec<ZipEntry>,
    at: String,
}

fn u16_at(b: &[u8], at: usize) -> std::result::Result<usize, String> {
    b.get(at..at + 2)
        .map(|s| u16::from_le_bytes([s[0], s[1]]) as usize)
        .ok_or_else(|| "truncated".to_string())
}

fn u32_at(b: &[u8], at: usize) -> std::result::Result<usize, String> {
    b.get(at..at + 4)
        .map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]]) as usize)
        .ok_or_else(|| "truncated".to_string())
}

impl ZipArchive {
    /// Read `path` and its central directory.
    pub fn open(path: &Path) -> Result<ZipArchive> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, "read", e))?;
        ZipArchive::from_bytes(bytes, &path.display().to_string())
    }

    /// Parse archive bytes; `at` names the source in errors.
    pub fn from_bytes(bytes: Vec<u8>, at: &str) -> Result<ZipArchive> {
        let entries = central_directory(&bytes)
            .map_err(|m| Error::invalid(at, format!("not a readable zip archive: {m}")))?;
        Ok(ZipArchive { bytes, entries, at: at.to_string() })
    }

    pub fn entries(&self) -> &[ZipEntry] {
        &self.entries
    }

    /// The uncompressed bytes of member `name`.
    pub fn read(&self, name: &str) -> Result<Vec<u8>> {
        let entry = self.entries.iter().find(|e| e.name == name).ok_or_else(|| {
            Error::invalid(&self.at, format!("the archive has no member '{name}'"))
        })?;
        self.read_entry(entry).map_err(|m| Error::invalid(&self.at, m))
    }

    fn read_entry(&self, e: &ZipEntry) -> std::result::Result<Vec<u8>, String> {
        let b = &self.bytes;
        let name = &e.name;
        if b.get(e.local_header..e.local_header + 4) != Some(&[0x50, 0x4b, 0x03, 0x04]) {
            return Err(format!("member '{name}': bad local header"));
        }
        let data_at =
            e.local_header + 30 + u16_at(b, e.local_header + 26)? + u16_at(b, e.local_header + 28)?;
        let raw = b
            .get(data_at..data_at + e.compressed_size)
            .ok_or(format!("member '{name}' truncated"))?;
        let data = match e.method {
            0 => raw.to_vec(),
            8 => miniz_oxide::inflate::decompress_to_vec(raw)
                .map_err(|err| format!("member '{name}': bad deflate data ({err:?})"))?,
            m => return Err(format!("member '{name}': compression method {m} is not supported")),
        };
        if crc32fast::hash(&data) != e.crc {
            return Err(format!("member '{name}': CRC mismatch (corrupt archive)"));
        }
        Ok(data)
    }

    /// Every member, in directory order (name, bytes).
    pub fn read_all(&self) -> Result<Vec<(String, Vec<u8>)>> {
        self.entries
            .iter()
            .map(|e| {
                let data = self.read_entry(e).map_err(|m| Error::invalid(&self.at, m))?;
                Ok((e.name.clone(), data))
            })
            .collect()
    }
}

fn central_directory(b: &[u8]) -> std::result::Result<Vec<ZipEntry>, String> {
    let eocd = (0..b.len().saturating_sub(21))
        .rev()
        .find(|&i| b[i..i + 4] == [0x50, 0x4b, 0x05, 0x06])
        .ok_or("no end of central directory")?;
    let count = u16_at(b, eocd + 10)?;
    let mut at = u32_at(b, eocd + 16)?;
    if at == 0xffff_ffff {
        return Err("zip64 archives (over 4 GB) are not supported".into());
    }
    let mut out = Vec::with_capacity(count);
    for _ in 0..count {
        if b.get(at..at + 4) != Some(&[0x50, 0x4b, 0x01, 0x02]) {
            return Err("corrupt central directory".into());
        }
        let (nlen, xlen, clen) = (u16_at(b, at + 28)?, u16_at(b, at + 30)?, u16_at(b, at + 32)?);
        let name = String::from_utf8_lossy(b.get(at + 46..at + 46 + nlen).ok_or("truncated")?)
            .into_owned();
        out.push(ZipEntry {
            name,
            method: u16_at(b, at + 10)?,
            crc: u32_at(b, at + 16)? as u32,
            compressed_size: u32_at(b, at + 20)?,
            local_header: u32_at(b, at + 42)?,
        });
        at += 46 + nlen + xlen + clen;
    }
    Ok(out)
}

//! Named arrays in safetensors files (model data such as body models, datasets): typed reads
//! that check dtype and shape and name the file and field on any mismatch, and an atomic
//! writer. Model checkpoints use [`crate::checkpoint`] instead (parameter ids and checksums).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensors, tensor::TensorView};

use crate::{Error, Result};

/// A safetensors file read into memory.
pub struct ArrayFile {
    path: PathBuf,
    bytes: Vec<u8>,
    metadata: HashMap<String, String>,
}

/// An expected shape: `None` entries match any size.
pub type Shape<'a> = &'a [Option<usize>];

impl ArrayFile {
    pub fn read(path: &Path) -> Result<ArrayFile> {
        let bytes = std::fs::read(path).map_err(|e| Error::io(path, "read", e))?;
        let (_, meta) = SafeTensors::read_metadata(&bytes)
            .map_err(|e| Error::invalid(path.display(), format!("not a safetensors file ({e})")))?;
        let metadata = meta.metadata().clone().unwrap_or_default();
        SafeTensors::deserialize(&bytes).map_err(|e| {
            Error::invalid(path.display(), format!("corrupt safetensors file ({e})"))
        })?;
        Ok(ArrayFile { path: path.to_path_buf(), bytes, metadata })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    pub fn metadata(&self, key: &str) -> Option<&str> {
        self.metadata.get(key).map(String::as_str)
    }

    pub fn names(&self) -> Vec<String> {
        let st = SafeTensors::deserialize(&self.bytes).expect("checked at read");
        let mut names: Vec<String> = st.names().into_iter().map(|s| s.to_string()).collect();
        names.sort();
        names
    }

    fn error(&self, name: &str, msg: impl std::fmt::Display) -> Error {
        Error::invalid(format!("{}: array '{name}'", self.path.display()), msg)
    }

    /// The raw little-endian bytes and shape of `name`, checked against `dtype` and `shape`.
    fn raw(&self, name: &str, dtype: Dtype, shape: Shape) -> Result<(Vec<usize>, &[u8])> {
        let st = SafeTensors::deserialize(&self.bytes).expect("checked at read");
        let view = st.tensor(name).map_err(|_| self.error(name, "missing"))?;
        if view.dtype() != dtype {
            return Err(self.error(name, format!("dtype {:?}, expected {dtype:?}", view.dtype())));
        }
        let got = view.shape().to_vec();
        let fits = got.len() == shape.len()
            && got.iter().zip(shape).all(|(g, s)| s.is_none_or(|s| s == *g));
        if !fits {
            let want: Vec<String> =
                shape.iter().map(|s| s.map_or("*".to_string(), |v| v.to_string())).collect();
            return Err(self.error(name, format!("shape {got:?}, expected [{}]", want.join(", "))));
        }
        // SAFETY of the lifetime: the view borrows self.bytes; re-slice it from there.
        let data = view.data();
        let start = data.as_ptr() as usize - self.bytes.as_ptr() as usize;
        Ok((got, &self.bytes[start..start + data.len()]))
    }

    /// A float32 array (shape, values); non-finite values are an error.
    pub fn f32(&self, name: &str, shape: Shape) -> Result<(Vec<usize>, Vec<f32>)> {
        let (shape, raw) = self.raw(name, Dtype::F32, shape)?;
        let values: Vec<f32> =
            raw.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(self.error(name, format!("non-finite value at flat index {i}")));
        }
        Ok((shape, values))
    }

    /// An int32 array (shape, values).
    pub fn i32(&self, name: &str, shape: Shape) -> Result<(Vec<usize>, Vec<i32>)> {
        let (shape, raw) = self.raw(name, Dtype::I32, shape)?;
        Ok((
            shape,
            raw.chunks_exact(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
        ))
    }

    /// An int32 array whose values must all lie in `0..bound`.
    pub fn indices(
        &self,
        name: &str,
        shape: Shape,
        bound: usize,
    ) -> Result<(Vec<usize>, Vec<usize>)> {
        let (shape, v) = self.i32(name, shape)?;
        if let Some(bad) = v.iter().find(|&&x| x < 0 || x as usize >= bound) {
            return Err(self.error(name, format!("index {bad} out of range 0..{bound}")));
        }
        Ok((shape, v.into_iter().map(|x| x as usize).collect()))
    }
}

/// Collects named arrays and writes them as one safetensors file (atomically).
#[derive(Default)]
pub struct ArrayWriter {
    entries: Vec<(String, Dtype, Vec<usize>, Vec<u8>)>,
    metadata: HashMap<String, String>,
}

impl ArrayWriter {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn metadata(&mut self, key: &str, value: impl Into<String>) -> &mut Self {
        self.metadata.insert(key.to_string(), value.into());
        self
    }

    pub fn f32(&mut self, name: &str, shape: &[usize], values: &[f32]) -> &mut Self {
        assert_eq!(
            shape.iter().product::<usize>(),
            values.len(),
            "array '{name}': shape/value count"
        );
        let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.entries.push((name.to_string(), Dtype::F32, shape.to_vec(), bytes));
        self
    }

    pub fn i32(&mut self, name: &str, shape: &[usize], values: &[i32]) -> &mut Self {
        assert_eq!(
            shape.iter().product::<usize>(),
            values.len(),
            "array '{name}': shape/value count"
        );
        let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        self.entries.push((name.to_string(), Dtype::I32, shape.to_vec(), bytes));
        self
    }

    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let views: Vec<(String, TensorView<'_>)> = self
            .entries
            .iter()
            .map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).expect("valid view")))
            .collect();
        safetensors::serialize(views, Some(self.metadata.clone()))
            .map_err(|e| Error::Encode(format!("safetensors: {e}")))
    }

    pub fn write(&self, path: &Path) -> Result<()> {
        motionkit_base::fs::write_atomic(path, &self.to_bytes()?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn typed_reads_check_dtype_shape_range_and_finiteness() {
        let dir = motionkit_base::fs::ScratchPath::new("motionkit-arrays");
        let path = dir.join("a.safetensors");
        let mut w = ArrayWriter::new();
        w.metadata("format", "test")
            .f32("x", &[2, 3], &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
            .f32("bad", &[1], &[f32::NAN])
            .i32("idx", &[3], &[0, 2, 5]);
        w.write(&path).unwrap();
        let f = ArrayFile::read(&path).unwrap();
        assert_eq!(f.metadata("format"), Some("test"));
        assert_eq!(f.f32("x", &[Some(2), None]).unwrap().1[4], 4.0);
        let msg = |e: Error| e.to_string();
        assert!(msg(f.f32("x", &[Some(3), None]).unwrap_err()).contains("expected [3, *]"));
        assert!(msg(f.f32("idx", &[None]).unwrap_err()).contains("dtype I32"));
        assert!(msg(f.f32("gone", &[None]).unwrap_err()).contains("'gone': missing"));
        assert!(msg(f.f32("bad", &[None]).unwrap_err()).contains("non-finite"));
        assert!(msg(f.indices("idx", &[None], 5).unwrap_err()).contains("index 5 out of range"));
        assert_eq!(f.indices("idx", &[None], 6).unwrap().1, vec![0, 2, 5]);
    }
}

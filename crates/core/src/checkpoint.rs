//! Checkpoints: a directory holding `model.safetensors` (named f32 tensors + checksum) and
//! `config.toml` (the config that built the model); atomic writes, precise load errors.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use serde::{Serialize, de::DeserializeOwned};

use crate::backend::{Tensor, TensorData, to_vec};
use crate::{Error, Result};

pub const WEIGHTS_FILE: &str = "model.safetensors";
pub const CONFIG_FILE: &str = "config.toml";
const FORMAT: &str = "motionkit-checkpoint-v1";

fn ckpt_err(path: &Path, msg: impl Into<String>) -> Error {
    Error::invalid(path.display(), msg.into())
}

fn io_err(path: &Path, what: &'static str, source: std::io::Error) -> Error {
    Error::io(path, what, source)
}

pub use motionkit_base::fs::write_atomic;

/// FNV-1a 64-bit hash, used as a checksum over all tensor bytes.
fn fnv1a(h: &mut u64, bytes: &[u8]) {
    for b in bytes {
        *h ^= *b as u64;
        *h = h.wrapping_mul(0x100_0000_01b3);
    }
}

/// Dotted paths of a module's float parameters with their values (in visiting order).
pub fn named_params<M: Module>(module: &M) -> Vec<(String, Vec<usize>, Vec<f32>, u64)> {
    struct V {
        path: Vec<String>,
        out: Vec<(String, Vec<usize>, Vec<f32>, u64)>,
    }
    impl ModuleVisitor for V {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            let t = p.val();
            self.out.push((self.path.join("."), t.dims().to_vec(), to_vec(t), p.id.val()));
        }
    }
    let mut v = V { path: Vec::new(), out: Vec::new() };
    module.visit(&mut v);
    v.out
}

/// Serialize a module's parameters to safetensors bytes.
pub fn weights_to_bytes<M: Module>(module: &M) -> Result<Vec<u8>> {
    let params = named_params(module);
    let mut seen = std::collections::HashSet::new();
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    let mut bufs: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    let mut ids = String::new();
    for (name, shape, vals, id) in params {
        ids.push_str(&format!("{name}={id};"));
        if !seen.insert(name.clone()) {
            return Err(Error::Backend(format!(
                "checkpoint: two parameters share the name '{name}'"
            )));
        }
        let bytes: Vec<u8> = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
        bufs.push((name, shape, bytes));
    }
    bufs.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, _, bytes) in &bufs {
        fnv1a(&mut h, name.as_bytes());
        fnv1a(&mut h, bytes);
    }
    let views: Vec<(String, TensorView<'_>)> = bufs
        .iter()
        .map(|(n, s, b)| {
            (n.clone(), TensorView::new(Dtype::F32, s.clone(), b).expect("valid tensor view"))
        })
        .collect();
    let mut meta = HashMap::new();
    meta.insert("format".to_string(), FORMAT.to_string());
    meta.insert("checksum".to_string(), format!("{h:016x}"));
    // parameter ids, so that a resumed optimizer state finds its parameters again
    meta.insert("param_ids".to_string(), ids);
    safetensors::serialize(views, Some(meta))
        .map_err(|e| Error::Encode(format!("checkpoint: serialize: {e}")))
}

/// Save `module` and the `config` that built it into directory `dir` (created if needed).
pub fn save<M: Module, C: Serialize>(dir: &Path, module: &M, config: &C) -> Result<()> {
    let cfg = toml::to_string_pretty(config)
        .map_err(|e| ckpt_err(&dir.join(CONFIG_FILE), format!("cannot serialize config: {e}")))?;
    let bytes = weights_to_bytes(module)?;
    write_atomic(&dir.join(WEIGHTS_FILE), &bytes)?;
    write_atomic(&dir.join(CONFIG_FILE), cfg.as_bytes())
}

/// A config that builds a model. Loading a checkpoint calls [`ModelConfig::validate`], so a
/// `config.toml` with an impossible combination is a one-line error, never a panic later.
pub trait ModelConfig: Serialize + DeserializeOwned {
    /// Check the combination of values; the error names the field and what was expected.
    fn validate(&self) -> std::result::Result<(), String>;
}

/// Read and validate the config of the checkpoint in `dir`.
pub fn load_config<C: ModelConfig>(dir: &Path) -> Result<C> {
    let path = dir.join(CONFIG_FILE);
    if !dir.is_dir() {
        return Err(ckpt_err(
            dir,
            "checkpoint directory not found (expected a directory with config.toml and model.safetensors)",
        ));
    }
    read_config_file(&path)
}

/// Read and validate a model config TOML (a checkpoint's `config.toml`, or one a user wrote).
pub fn read_config_file<C: ModelConfig>(path: &Path) -> Result<C> {
    let text = std::fs::read_to_string(path).map_err(|e| io_err(path, "read model config", e))?;
    let config: C = toml::from_str(&text)
        .map_err(|e| ckpt_err(path, format!("invalid config: {}", e.message())))?;
    config.validate().map_err(|msg| ckpt_err(path, msg))?;
    Ok(config)
}

/// Parsed weights file: name -> (shape, values).
pub struct Weights {
    pub path: PathBuf,
    pub tensors: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    /// Parameter ids recorded at save time (path -> id).
    pub ids: HashMap<String, u64>,
}

/// Read and verify a safetensors weights file written by [`save`].
pub fn read_weights(path: &Path) -> Result<Weights> {
    let bytes = std::fs::read(path).map_err(|e| io_err(path, "read checkpoint weights", e))?;
    let (_, meta) = SafeTensors::read_metadata(&bytes)
        .map_err(|e| ckpt_err(path, format!("corrupt safetensors file: {e}")))?;
    let st = SafeTensors::deserialize(&bytes)
        .map_err(|e| ckpt_err(path, format!("corrupt safetensors file: {e}")))?;
    let meta = meta.metadata().clone().unwrap_or_default();
    if meta.get("format").map(String::as_str) != Some(FORMAT) {
        return Err(ckpt_err(
            path,
            format!("not a motionkit checkpoint (metadata 'format' is not '{FORMAT}')"),
        ));
    }
    let mut tensors = BTreeMap::new();
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    let mut names: Vec<String> = st.names().into_iter().map(|s| s.to_string()).collect();
    names.sort();
    for name in names {
        let view = st.tensor(&name).map_err(|e| ckpt_err(path, format!("tensor '{name}': {e}")))?;
        if view.dtype() != Dtype::F32 {
            return Err(ckpt_err(
                path,
                format!("tensor '{name}': dtype {:?}, expected F32", view.dtype()),
            ));
        }
        fnv1a(&mut h, name.as_bytes());
        fnv1a(&mut h, view.data());
        let vals: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        tensors.insert(name, (view.shape().to_vec(), vals));
    }
    if meta.get("checksum") != Some(&format!("{h:016x}")) {
        return Err(ckpt_err(path, "checksum mismatch: the weights file is corrupt"));
    }
    let ids = meta
        .get("param_ids")
        .map(|s| {
            s.split(';')
                .filter_map(|kv| kv.split_once('='))
                .filter_map(|(k, v)| v.parse::<u64>().ok().map(|v| (k.to_string(), v)))
                .collect()
        })
        .unwrap_or_default();
    Ok(Weights { path: path.to_path_buf(), tensors, ids })
}

/// Load weights into `module` (built from the checkpoint's config). Every parameter must be
/// present with the same shape, and the file may hold no extra tensors.
pub fn load_weights<M: Module>(dir: &Path, module: M) -> Result<M> {
    let w = read_weights(&dir.join(WEIGHTS_FILE))?;
    apply_weights(&w, module)
}

/// Copy the tensors of `w` into `module`, with precise errors for the first mismatch.
pub fn apply_weights<M: Module>(w: &Weights, module: M) -> Result<M> {
    struct L<'a> {
        w: &'a Weights,
        path: Vec<String>,
        used: usize,
        err: Option<String>,
    }
    impl ModuleMapper for L<'_> {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.pop();
        }
        fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
            if self.err.is_some() {
                return p;
            }
            let name = self.path.join(".");
            let Some((shape, vals)) = self.w.tensors.get(&name) else {
                self.err = Some(format!(
                    "tensor '{name}' is missing from the file (the config expects it)"
                ));
                return p;
            };
            let want = p.val().dims().to_vec();
            if *shape != want {
                self.err = Some(format!(
                    "tensor '{name}' has shape {shape:?} in the file but the config builds {want:?}: the checkpoint was made with another config"
                ));
                return p;
            }
            self.used += 1;
            let (id, old, mapper) = p.consume();
            let id = self.w.ids.get(&name).map(|&v| ParamId::from(v)).unwrap_or(id);
            let grad = old.is_require_grad();
            let t: Tensor<D> =
                Tensor::from_data(TensorData::new(vals.clone(), shape.clone()), &old.device());
            Param::from_mapped_value(id, if grad { t.require_grad() } else { t }, mapper)
        }
    }
    let mut l = L { w, path: Vec::new(), used: 0, err: None };
    let m = module.map(&mut l);
    if let Some(e) = l.err {
        return Err(ckpt_err(&w.path, e));
    }
    if l.used != w.tensors.len() {
        let expected: std::collections::HashSet<String> =
            named_params(&m).into_iter().map(|p| p.0).collect();
        let extra = w.tensors.keys().find(|k| !expected.contains(*k)).cloned().unwrap_or_default();
        return Err(ckpt_err(
            &w.path,
            format!("tensor '{extra}' in the file is not part of the model built by the config"),
        ));
    }
    Ok(m)
}

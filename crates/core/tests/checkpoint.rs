//! Checkpoint round trip, atomic writes, and the errors for missing, corrupt and mismatched files.

use motionkit_core::backend::{cpu, tensor, to_vec};
use motionkit_core::checkpoint::{self, CONFIG_FILE, WEIGHTS_FILE};
use motionkit_core::nn::{Mlp, MlpConfig, NormKind};

fn tmpdir(name: &str) -> motionkit_base::fs::ScratchPath {
    motionkit_base::fs::ScratchPath::new(&format!("mk-ckpt-{name}"))
}

fn model(widths: Vec<usize>) -> (MlpConfig, Mlp) {
    let cfg = MlpConfig::new(widths).with_norm(NormKind::Layer);
    let m = cfg.init(&cpu());
    (cfg, m)
}

#[test]
fn round_trip_restores_outputs_and_config() {
    let dir = tmpdir("rt");
    let (cfg, m) = model(vec![3, 8, 2]);
    checkpoint::save(&dir, &m, &cfg).unwrap();
    assert!(dir.join(WEIGHTS_FILE).is_file() && dir.join(CONFIG_FILE).is_file());
    let no_tmp = std::fs::read_dir(&dir)
        .unwrap()
        .all(|e| !e.unwrap().file_name().to_string_lossy().ends_with(".tmp"));
    assert!(no_tmp, "no temp files left behind");
    let cfg2: MlpConfig = checkpoint::load_config(&dir).unwrap();
    assert_eq!(cfg2, cfg);
    let fresh = cfg2.init(&cpu());
    let x = tensor(vec![0.1, -0.4, 2.0, 1.0, 0.0, -1.0], [2, 3], &cpu());
    assert_ne!(
        to_vec(fresh.forward(x.clone())),
        to_vec(m.forward(x.clone())),
        "fresh init differs"
    );
    let loaded = checkpoint::load_weights(&dir, fresh).unwrap();
    assert_eq!(to_vec(loaded.forward(x.clone())), to_vec(m.forward(x)));
    // parameter ids survive (needed to resume optimizer state)
    let ids = |m: &Mlp| checkpoint::named_params(m).into_iter().map(|p| p.3).collect::<Vec<_>>();
    assert_eq!(ids(&loaded), ids(&m));
}

#[test]
fn shape_mismatch_names_the_first_tensor() {
    let dir = tmpdir("shape");
    let (cfg, m) = model(vec![3, 8, 2]);
    checkpoint::save(&dir, &m, &cfg).unwrap();
    let (_, other) = model(vec![3, 16, 2]);
    let err = checkpoint::load_weights(&dir, other).unwrap_err().to_string();
    assert!(err.contains(WEIGHTS_FILE), "{err}");
    assert!(
        err.contains("layers.0.weight") && err.contains("[3, 8]") && err.contains("[3, 16]"),
        "{err}"
    );
}

#[test]
fn missing_and_extra_tensors_are_errors() {
    let dir = tmpdir("extra");
    let (cfg, m) = model(vec![3, 8, 8, 2]);
    checkpoint::save(&dir, &m, &cfg).unwrap();
    let (_, smaller) = model(vec![3, 8, 2]);
    let err = checkpoint::load_weights(&dir, smaller).unwrap_err().to_string();
    assert!(err.contains("not part of the model") || err.contains("shape"), "{err}");
    let dir2 = tmpdir("missing");
    let (cfg, m) = model(vec![3, 8, 2]);
    checkpoint::save(&dir2, &m, &cfg).unwrap();
    let (_, bigger) = model(vec![3, 8, 8, 2]);
    let err = checkpoint::load_weights(&dir2, bigger).unwrap_err().to_string();
    assert!(err.contains("missing from the file") || err.contains("shape"), "{err}");
}

#[test]
fn corrupt_truncated_and_absent_files_are_clear_errors() {
    let dir = tmpdir("corrupt");
    let (cfg, m) = model(vec![3, 8, 2]);
    checkpoint::save(&dir, &m, &cfg).unwrap();
    let path = dir.join(WEIGHTS_FILE);
    let mut bytes = std::fs::read(&path).unwrap();
    let last = bytes.len() - 3;
    bytes[last] ^= 0x55; // flip bits inside tensor data
    std::fs::write(&path, &bytes).unwrap();
    let err = checkpoint::load_weights(&dir, cfg.init(&cpu())).unwrap_err().to_string();
    assert!(err.contains("checksum") && err.contains(WEIGHTS_FILE), "{err}");
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    let err = checkpoint::load_weights(&dir, cfg.init(&cpu())).unwrap_err().to_string();
    assert!(err.contains("corrupt safetensors"), "{err}");
    std::fs::remove_file(&path).unwrap();
    let err = checkpoint::load_weights(&dir, cfg.init(&cpu())).unwrap_err().to_string();
    assert!(err.contains(WEIGHTS_FILE) && err.contains("read"), "{err}");
    std::fs::write(dir.join(CONFIG_FILE), "widths = \"oops\"").unwrap();
    let err = checkpoint::load_config::<MlpConfig>(&dir).unwrap_err().to_string();
    assert!(err.contains(CONFIG_FILE) && err.contains("invalid config"), "{err}");
    let err = checkpoint::load_config::<MlpConfig>(&tmpdir("nowhere")).unwrap_err().to_string();
    assert!(err.contains("not found"), "{err}");
}

#[test]
fn atomic_write_replaces_whole_file() {
    let dir = tmpdir("atomic");
    let p = dir.join("a.txt");
    checkpoint::write_atomic(&p, b"first version").unwrap();
    checkpoint::write_atomic(&p, b"second").unwrap();
    assert_eq!(std::fs::read(&p).unwrap(), b"second");
    assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
}

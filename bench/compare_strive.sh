#!/usr/bin/env bash
# STRIVE speed side by side: `motionkit strive bench` (traffic-model step, scenarios per minute)
# and the PyTorch twin of the same traffic model (bench/pytorch/strive_model.py), one after the
# other on this machine.
#   bash bench/compare_strive.sh            PYTHON=/path/to/python bash bench/compare_strive.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
threads=${THREADS:-$(nproc)}
cargo build -q --release -p motionkit-cli
out=$(mktemp -d)
./target/release/motionkit --threads "$threads" -q strive bench | tee "$out/rust.txt"
if "$PY" -c "import torch" 2>/dev/null; then
  (cd bench/pytorch && THREADS=$threads "$PY" strive_model.py 2>/dev/null) | tee "$out/torch.txt"
  ms() { grep "^bench $1 " "$2" | sed -n 's/.*median_ms= *\([0-9.]*\).*/\1/p'; }
  r=$(ms strive_model_b8_fwd_bwd "$out/rust.txt")
  t=$(ms strive_model_b8_fwd_bwd "$out/torch.txt")
  ts=$(ms strive_model_b8_fwd_bwd_split "$out/torch.txt")
  awk -v a="$r" -v b="$t" 'BEGIN{printf "traffic model fwd+bwd, 8 scenes x 12 vehicles:  motionkit %.1f ms  PyTorch (reference form) %.1f ms  ratio %.2f\n", a, b, a/b}'
  awk -v a="$r" -v b="$ts" 'BEGIN{printf "the same, PyTorch with the first edge layer split as motionkit:  %.1f ms  ratio %.2f\n", b, a/b}'
else
  echo "PyTorch is not importable with $PY: printed motionkit numbers only."
fi
rm -rf "$out"

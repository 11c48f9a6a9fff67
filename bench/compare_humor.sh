#!/usr/bin/env bash
# HuMoR speed side by side: `motionkit humor bench` (training step, 90-step rollouts at batch
# 1 and 50) and the PyTorch twin bench/pytorch/humor_cvae.py, one after the other.
#   bash bench/compare_humor.sh            PYTHON=/path/to/python bash bench/compare_humor.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
threads=${THREADS:-$(nproc)}
cargo build -q --release -p motionkit-cli
out=$(mktemp -d)
./target/release/motionkit --threads "$threads" -q humor bench --no-fit | tee "$out/rust.txt"
if "$PY" -c "import torch" 2>/dev/null; then
  (cd bench/pytorch && THREADS=$threads "$PY" humor_cvae.py 2>/dev/null) | tee "$out/torch.txt"
  for name in humor_train_b32_w10_fwd_bwd humor_rollout_90_b1 humor_rollout_90_b50; do
    r=$(grep "^bench $name " "$out/rust.txt" | sed -n 's/.*median_ms= *\([0-9.]*\).*/\1/p')
    t=$(grep "^bench $name " "$out/torch.txt" | sed -n 's/.*median_ms= *\([0-9.]*\).*/\1/p')
    awk -v n="$name" -v a="$r" -v b="$t" 'BEGIN{printf "%-30s motionkit %8.1f ms  PyTorch %8.1f ms  ratio %.2f\n", n, a, b, a/b}'
  done
else
  echo "PyTorch is not importable with $PY: printed motionkit numbers only."
fi
rm -rf "$out"

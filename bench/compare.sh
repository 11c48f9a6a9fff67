#!/usr/bin/env bash
# Run the motionkit benchmarks and, when PyTorch is importable, the same workloads in PyTorch,
# one after the other on this machine, and print motionkit/PyTorch median ratios (>1: motionkit slower).
#   bash bench/compare.sh [FILTER]          PYTHON=/path/to/python bash bench/compare.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
threads=${MOTIONKIT_THREADS:-$(nproc)}
export MOTIONKIT_THREADS=$threads RAYON_NUM_THREADS=$threads
out=$(mktemp -d)
cargo bench -q -p motionkit-core --bench blocks -- ${1:-} | tee "$out/rust.txt"
if "$PY" -c "import torch" 2>/dev/null; then
  "$PY" bench/pytorch/blocks.py ${1:-} | tee "$out/torch.txt"
  echo
  printf '%-34s %12s %12s %8s\n' workload motionkit_ms pytorch_ms ratio
  while read -r _ name rest; do
    r=$(sed -n 's/.*median_ms= *\([0-9.]*\).*/\1/p' <<<"$rest")
    # a `_rolled` row (the MLP opened for the rollout) does the work of PyTorch's plain row
    t=$(grep -E "^bench ${name%_rolled} " "$out/torch.txt" | sed -n 's/.*median_ms= *\([0-9.]*\).*/\1/p' || true)
    [ -n "$t" ] || continue
    printf '%-34s %12.3f %12.3f %8.2f\n' "$name" "$r" "$t" "$(awk -v a="$r" -v b="$t" 'BEGIN{print a/b}')"
  done < <(grep '^bench ' "$out/rust.txt")
else
  echo "PyTorch is not importable with $PY: printed motionkit numbers only (pip install torch, or set PYTHON)."
fi
rm -rf "$out"

#!/usr/bin/env bash
# TRACE speed side by side: `motionkit trace bench` (with the plan latency of the shipped
# distilled students, each with clean and adam guidance) and the PyTorch twin of the same denoiser
# (bench/pytorch/trace_unet.py), one after the other on this machine, with motionkit/PyTorch ratios.
#   bash bench/compare_trace.sh            PYTHON=/path/to/python bash bench/compare_trace.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
threads=${MOTIONKIT_THREADS:-$(nproc)}
export MOTIONKIT_THREADS=$threads
cargo build -q --release -p motionkit-cli
out=$(mktemp -d)
./target/release/motionkit --threads "$threads" -q trace bench \
  --distilled models/trace-distilled-4 --distilled models/trace-distilled-2 | tee "$out/rust.txt"
if "$PY" -c "import torch" 2>/dev/null; then
  "$PY" bench/pytorch/trace_unet.py 2>/dev/null | tee "$out/torch.txt"
  r1=$(grep 'denoiser forward+backward' "$out/rust.txt" | awk '{print $(NF-1)}')
  t1=$(grep 'denoiser fwd+bwd' "$out/torch.txt" | sed -n 's/.*median_ms= *\([0-9.]*\).*/\1/p')
  r2=$(grep 'training step fwd+bwd+Adam' "$out/rust.txt" | awk '{print $(NF-1)}')
  t2=$(grep 'training step fwd+bwd+Adam' "$out/torch.txt" | sed -n 's/.*median_ms= *\([0-9.]*\).*/\1/p')
  echo
  awk -v a="$r1" -v b="$t1" 'BEGIN{printf "guided denoising step, batch 400:  motionkit %.1f ms  PyTorch %.1f ms  ratio %.2f\n", a, b, a/b}'
  awk -v a="$r2" -v b="$t2" 'BEGIN{printf "training step, batch 64:           motionkit %.1f ms  PyTorch %.1f ms  ratio %.2f\n", a, b, a/b}'
else
  echo "PyTorch is not importable with $PY: printed motionkit numbers only."
fi
rm -rf "$out"

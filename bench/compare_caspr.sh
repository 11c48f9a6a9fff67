#!/usr/bin/env bash
# CaSPR speed side by side: `motionkit caspr bench` (FPS + ball query on 4096 points, a
# TPointNet++ forward + backward, a CNF log-likelihood step with the exact trace, sampling
# 2048 points) and the PyTorch twins bench/pytorch/caspr_cnf.py and caspr_tpointnet.py, one
# after the other on the same threads.
#   bash bench/compare_caspr.sh            PYTHON=/path/to/python bash bench/compare_caspr.sh
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
threads=${THREADS:-$(nproc)}
cargo build -q --release -p motionkit-cli
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
./target/release/motionkit --threads "$threads" -q caspr bench --json "$out/rust.json"
if "$PY" -c "import torch" 2>/dev/null; then
  (cd bench/pytorch && THREADS=$threads "$PY" caspr_cnf.py && THREADS=$threads "$PY" caspr_tpointnet.py) |
    tee "$out/torch.txt"
  "$PY" - "$out/rust.json" "$out/torch.txt" <<'PY'
import json, re, sys
rust = {r["key"]: r for r in json.load(open(sys.argv[1]))}
for line in open(sys.argv[2]):
    m = re.match(r"bench (\S+)\s+median_ms=\s*([0-9.]+)", line)
    # a PyTorch row NAME_packed is another form of the same work as motionkit's NAME
    key = m and re.sub(r"_packed$", "", m.group(1))
    if m and key in rust:
        r, t = rust[key]["median_ms"], float(m.group(2))
        print(f"{m.group(1):<36} motionkit {r:9.1f} ms  PyTorch {t:9.1f} ms  ratio {r / t:.2f}")
PY
else
  echo "PyTorch is not importable with $PY: printed motionkit numbers only."
fi

#!/usr/bin/env bash
# PACER's simulator side by side: motionkit's MuJoCo bindings (`motionkit pacer bench`) and
# MuJoCo's own Python bindings stepping the same MJCF bare (bench/pacer/mujoco_bare.py), one
# thread each, in one run. PYTHON must import mujoco 4.2.0 (`pip install mujoco==4.2.0`).
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
BIN=${MOTIONKIT:-target/release/motionkit}
SECONDS_EACH=${SECONDS_EACH:-3}
tmp=$(mktemp -d); trap 'rm -rf "$tmp"' EXIT
"$BIN" pacer humanoid --out "$tmp/h" >/dev/null
ours=$("$BIN" --threads "${THREADS:-2}" pacer bench --json --seconds "$SECONDS_EACH" 2>/dev/null)
echo "$ours"
if "$PY" -c "import mujoco" 2>/dev/null; then
  theirs=$("$PY" bench/pacer/mujoco_bare.py "$tmp/h/humanoid.xml" "$SECONDS_EACH")
  echo "$theirs"
  "$PY" - "$ours" "$theirs" <<'PYEOF'
import json, sys
a, b = json.loads(sys.argv[1]), json.loads(sys.argv[2])
print(f"physics steps/s: motionkit {a['physics_steps_per_s']:.0f}, MuJoCo Python {b['physics_steps_per_s']:.0f}, ratio (Python time / motionkit time) {a['physics_steps_per_s'] / b['physics_steps_per_s']:.2f}")
PYEOF
else
  echo "mujoco is not importable by $PY: the Python side is skipped"
fi

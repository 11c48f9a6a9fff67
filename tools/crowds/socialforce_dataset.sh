#!/usr/bin/env bash
# A motionkit dataset of PySocialForce corridor crowds, made the way a user imports their own
# recordings: ETH/UCY text files at 2.5 Hz plus WKT walls, through `motionkit trace data import`.
#
#   tools/crowds/socialforce_dataset.sh OUT [SCENES] [SEED]
#
# Needs python3 with pysocialforce==1.1.2 (pip) and motionkit on PATH (or MOTIONKIT=path).
# Scenes 0..SCENES-1 are split by index: the first 70 % train, the next 10 % val, the rest test.
set -euo pipefail
out=${1:?usage: socialforce_dataset.sh OUT [SCENES] [SEED]}
scenes=${2:-60}
seed=${3:-1}
motionkit=${MOTIONKIT:-motionkit}
python=${PYTHON:-python3}
here=$(cd "$(dirname "$0")" && pwd)
if [ -e "$out" ]; then
    echo "error: $out exists; choose another OUT" >&2
    exit 1
fi
raw=$(mktemp -d)
trap 'rm -rf "$raw"' EXIT
"$python" "$here/socialforce_crowds.py" --out "$raw" --scenes "$scenes" --seed "$seed"
mkdir -p "$out"/train "$out"/val "$out"/test
for i in $(seq 0 $((scenes - 1))); do
    name=$(printf corridor%03d "$i")
    if [ "$i" -lt $((scenes * 7 / 10)) ]; then split=train
    elif [ "$i" -lt $((scenes * 8 / 10)) ]; then split=val
    else split=test; fi
    "$motionkit" -q trace data import "$raw/$name.txt" --fps 25 --obstacles "$raw/$name.wkt" \
        --out "$out/$split" >/dev/null
done
cat >"$out/dataset.toml" <<TOML
generator = "PySocialForce 1.1.2 corridors via tools/crowds/socialforce_dataset.sh"
scenes = $scenes
seed = $seed
TOML
echo "wrote $scenes PySocialForce scenes to $out (train/val/test by index)"

#!/usr/bin/env bash
# Build a release archive that works without a checkout:
#   motionkit-VERSION-TARGET/bin/{motionkit,idm-planner}
#   motionkit-VERSION-TARGET/share/motionkit/{models,data,examples}
# The binary finds the assets in ../share/motionkit beside it; `motionkit models install
# --from motionkit-VERSION-TARGET/share/motionkit` copies them into MOTIONKIT_HOME.
# Usage: tools/release.sh [OUT_DIR]   (default: target/release-archive)
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/release-archive}
version=$(sed -n 's/^version = "\(.*\)"/\1/p' Cargo.toml | head -1)
target=$(rustc -vV | sed -n 's/^host: //p')
name="motionkit-$version-$target"
cargo build --release --locked -p motionkit-cli -p motionkit-example-idm-planner
stage="$out/$name"
rm -rf "$stage" && mkdir -p "$stage/bin" "$stage/share/motionkit"
cp target/release/motionkit target/release/idm-planner "$stage/bin/"
for d in models data examples; do
  # shipped checkpoints without their training state (train/ holds optimizer snapshots)
  tar -C . --exclude='*/train' --exclude='__pycache__' -cf - "$d" | tar -C "$stage/share/motionkit" -xf -
done
cp README.md "$stage/"
tar -C "$out" -czf "$out/$name.tar.gz" "$name"
echo "$out/$name.tar.gz"

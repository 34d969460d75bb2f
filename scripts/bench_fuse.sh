#!/usr/bin/env bash
# Times `lamvs fuse` (dypcd_dtu) on 49 synthetic views at 864x1152 (GT depth + noise, 10
# sources per view) beside the NumPy transcription of the official filter, same files, same run.
#   scripts/bench_fuse.sh [DIR]   (default /tmp/lamvs-bench-fuse; ~2 GB of files)
set -euo pipefail
cd "$(dirname "$0")/.."
DIR=${1:-/tmp/lamvs-bench-fuse}
SIGMA=${SIGMA:-0.5}
cargo build --release -p mvs --bin lamvs --example fuse_bench
if [ ! -f "$DIR/test/scan1/pair.txt" ]; then
  target/release/lamvs synth --out "$DIR" --size 864x1152 --views 49 --layouts test \
    --supersample 1 --image-format jpg --quiet
fi
RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2} target/release/examples/fuse_bench "$DIR/test/scan1" "$DIR/out" --sigma "$SIGMA"
python3 tests/fixtures/fusion/gen_fusion_goldens.py --bench "$DIR/out" "$DIR/test/scan1"

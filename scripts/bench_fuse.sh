#!/usr/bin/env bash
# Times `lamvs fuse` (dypcd_dtu) on 49 synthetic views at 864x1152 (GT depth + N(0, 0.5^2), 10
# sources per view) and the NumPy transcription of the official filter on the same files in
# the same run. NumPy takes ~6 CPU-seconds per reference view, so it runs on the first
# $REFS reference views (default 4), and lamvs runs on those too, beside its full 49-view run.
# Both print wall and CPU seconds (CPU is the measure on a shared machine).
#   scripts/bench_fuse.sh [DIR]   (default /tmp/lamvs-bench-fuse; ~2 GB of files)
set -euo pipefail
cd "$(dirname "$0")/.."
DIR=${1:-/tmp/lamvs-bench-fuse}
SIGMA=${SIGMA:-0.5}
REFS=${REFS:-4}
export RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-2} OMP_NUM_THREADS=2 OPENBLAS_NUM_THREADS=2
cargo build --release -p mvs --bin lamvs --example fuse_bench
if [ ! -f "$DIR/test/scan1/pair.txt" ]; then
  target/release/lamvs synth --out "$DIR" --size 864x1152 --views 49 --layouts test \
    --supersample 1 --image-format jpg --quiet
fi
target/release/examples/fuse_bench "$DIR/test/scan1" "$DIR/out" --sigma "$SIGMA"
target/release/examples/fuse_bench "$DIR/test/scan1" "$DIR/out" --reuse --refs "$REFS"
python3 tests/fixtures/fusion/gen_fusion_goldens.py --bench "$DIR/out" "$DIR/test/scan1" --refs "$REFS"

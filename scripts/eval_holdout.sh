#!/usr/bin/env bash
# Scores a model the way issue 11's acceptance states it, with lamvs's own infer / fuse / eval:
#   * ten held-out synthetic scenes (seeds 9000-9009, never used in training: the training run
#     uses seeds 1000-1153), rich preset, arcs (even seeds) and rings (odd seeds), 10 cameras,
#     256x320, N' = 5: depth errors in hypothesis intervals, fused-cloud accuracy / completeness;
#   * the Middlebury temple at 480x640, N' = 5, dypcd_dtu with interval-scaled thresholds:
#     silhouette precision / completeness.
# Usage: scripts/eval_holdout.sh MODEL.safetensors OUT_DIR   (needs target/release/lamvs)
set -euo pipefail
model=${1:?model safetensors}
out=${2:?output folder}
lamvs=${LAMVS:-target/release/lamvs}
mkdir -p "$out"
for i in 0 1 2 3 4 5 6 7 8 9; do
  seed=$((9000 + i))
  rig=$([ $((i % 2)) -eq 0 ] && echo arc || echo ring)
  scene="$out/synth/s$seed"
  [ -f "$scene/test/scan1/pair.txt" ] || "$lamvs" synth --out "$scene" --preset rich --rig "$rig" \
    --seed "$seed" --views 10 --size 256x320 --layouts test --quiet
  mkdir -p "$out/synth/run$seed"
  ln -sfn "$(cd "$scene/test/scan1" && pwd)" "$out/synth/run$seed/s$seed"
  "$lamvs" infer "$out/synth/run$seed/s$seed" --model "$model" --out "$out/synth/infer" --views 5 --quiet
  "$lamvs" eval depth "$out/synth/infer" --scene "$out/synth/run$seed/s$seed" > "$out/synth/depth_s$seed.txt"
  "$lamvs" fuse "$out/synth/infer" --scene "$out/synth/run$seed/s$seed" --method dypcd_dtu --quiet > "$out/synth/fuse_s$seed.txt"
  "$lamvs" eval cloud "$out/synth/infer/s$seed.ply" --gt "$scene/test/scan1/gt_points.ply" > "$out/synth/cloud_s$seed.txt" 2>&1 || echo "s$seed: no cloud score (see $out/synth/cloud_s$seed.txt)"
done
"$lamvs" infer tests/fixtures/middlebury_temple --model "$model" --out "$out/temple" --views 5 --max-size 480x640 --quiet
"$lamvs" fuse "$out/temple" --scene tests/fixtures/middlebury_temple --method dypcd_dtu --quiet | tee "$out/temple_fuse.txt"
"$lamvs" eval silhouette "$out/temple/middlebury_temple.ply" --scene tests/fixtures/middlebury_temple 2>&1 | tee "$out/temple_silhouette.txt" || true

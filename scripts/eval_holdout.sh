#!/usr/bin/env bash
# Scores a model on scenes it never trained on, with lamvs's own synth / infer / fuse / eval:
#   * held-out synthetic scenes (default seeds 9000-9009; the training run uses seeds 1000-1153),
#     rich preset, arcs (even seeds) and rings (odd seeds), 10 cameras, 256x320, N' = 5 (NVIEWS):
#     depth errors in hypothesis intervals against the exact GT, fused-cloud accuracy / completeness;
#   * the Middlebury temple at 480x640, N' = 5, dypcd_dtu (METHOD) with interval-scaled thresholds:
#     silhouette precision / completeness, and depth at the COLMAP tracks re-triangulated with
#     the GT cameras (`lamvs eval tracks`, tests/fixtures/colmap_temple): median relative error
#     where the final masks keep the pixel, and the share of observations they keep.
# Writes OUT/summary.md: one row per synthetic scene, their mean, and the temple's figures.
#
# Usage: scripts/eval_holdout.sh MODEL.safetensors OUT_DIR   (needs target/release/lamvs)
# Environment (all optional):
#   LAMVS=path/to/lamvs      the binary (default target/release/lamvs)
#   SEEDS="9000 9001 ..."    synthetic seeds (default 9000..9009)
#   PRESET=rich|studio       lamvs synth --preset (default rich; studio: turntable objects)
#   RIG=parity|arc|ring|mixed  parity: arcs on even seeds, rings on odd ones (default)
#   SIZE=256x320 VIEWS=10    synthetic image size and cameras
#   NVIEWS=5                 N', the views per inference (reference + N' - 1 sources)
#   METHOD=dypcd_dtu         the fusion filter (dypcd: the plain dynamic filter, SPEC §9.3)
#   INFER_FLAGS="..."        extra `lamvs infer` options, e.g. --variance-baseline for a variance model
#   TEMPLE=0                 skip the temple
#   PICTURES=1               also OUT/temple_panel.png (reference | depth | confidence | kept
#                            pixels of view 8) and OUT/temple_render.png (the fused cloud from
#                            that camera): `lamvs demo --model MODEL`'s pictures (temple input
#                            288x384, the demo's own setting), so they match the demo of docs/inference.md
set -euo pipefail
model=${1:?model safetensors}
out=${2:?output folder}
lamvs=${LAMVS:-target/release/lamvs}
seeds=${SEEDS:-$(seq -s ' ' 9000 9009)}
preset=${PRESET:-rich}
size=${SIZE:-256x320}
views=${VIEWS:-10}
rig_choice=${RIG:-parity}
temple=${TEMPLE:-1}
pictures=${PICTURES:-0}
nviews=${NVIEWS:-5}
method=${METHOD:-dypcd_dtu}
read -r -a infer_flags <<< "${INFER_FLAGS:-}"

mkdir -p "$out"
summary="$out/summary.md"
{
  echo "model: $model (N' = $nviews, $method${INFER_FLAGS:+, infer $INFER_FLAGS})"
  echo
  echo "| seed | preset | rig | abs (intervals) | > 2 intervals % | > 8 intervals % | points | accuracy | completeness |"
  echo "|---|---|---|---|---|---|---|---|---|"
} > "$summary.tmp"
sum_abs=0; sum2=0; sum8=0; count=0; sum_acc=0; sum_comp=0; clouds=0
for seed in $seeds; do
  rig=$rig_choice
  [ "$rig" = parity ] && rig=$([ $((seed % 2)) -eq 0 ] && echo arc || echo ring)
  scene="$out/synth/s$seed"
  [ -f "$scene/test/scan1/pair.txt" ] || "$lamvs" synth --out "$scene" --preset "$preset" --rig "$rig" \
    --seed "$seed" --views "$views" --size "$size" --layouts test --quiet > /dev/null
  mkdir -p "$out/synth/run$seed"
  ln -sfn "$(cd "$scene/test/scan1" && pwd)" "$out/synth/run$seed/s$seed"
  "$lamvs" infer "$out/synth/run$seed/s$seed" --model "$model" --out "$out/synth/infer" --views "$nviews" "${infer_flags[@]}" --quiet
  "$lamvs" eval depth "$out/synth/infer" --scene "$out/synth/run$seed/s$seed" > "$out/synth/depth_s$seed.txt"
  "$lamvs" fuse "$out/synth/infer" --scene "$out/synth/run$seed/s$seed" --method "$method" --quiet > "$out/synth/fuse_s$seed.txt"
  "$lamvs" eval cloud "$out/synth/infer/s$seed.ply" --gt "$scene/test/scan1/gt_points.ply" > "$out/synth/cloud_s$seed.txt" 2>&1 || true
  # The scene row of `eval depth`: view pixels abs >2 >4 >8 abs/int >2i >4i >8i.
  read -r abs_iv t2 t8 < <(awk '$1 == "scene" { print $7, $8, $10 }' "$out/synth/depth_s$seed.txt")
  points=$(grep -o 'kept [0-9]* points' "$out/synth/fuse_s$seed.txt" | head -1 | awk '{print $2}')
  acc=$(awk '/accuracy/ { for (i = 1; i <= NF; i++) if ($i ~ /^[0-9.]+$/) { print $i; exit } }' "$out/synth/cloud_s$seed.txt")
  comp=$(awk '/completeness/ { for (i = 1; i <= NF; i++) if ($i ~ /^[0-9.]+$/) { print $i; exit } }' "$out/synth/cloud_s$seed.txt")
  [ "$preset" = studio ] && rig=studio
  echo "| $seed | $preset | $rig | $abs_iv | $t2 | $t8 | ${points:-0} | ${acc:-–} | ${comp:-–} |" >> "$summary.tmp"
  sum_abs=$(awk -v a="$sum_abs" -v b="$abs_iv" 'BEGIN { print a + b }')
  sum2=$(awk -v a="$sum2" -v b="$t2" 'BEGIN { print a + b }')
  sum8=$(awk -v a="$sum8" -v b="$t8" 'BEGIN { print a + b }')
  count=$((count + 1))
  if [ -n "$acc" ] && [ -n "$comp" ]; then
    sum_acc=$(awk -v a="$sum_acc" -v b="$acc" 'BEGIN { print a + b }')
    sum_comp=$(awk -v a="$sum_comp" -v b="$comp" 'BEGIN { print a + b }')
    clouds=$((clouds + 1))
  fi
done
awk -v a="$sum_abs" -v b="$sum2" -v c="$sum8" -v n="$count" -v x="$sum_acc" -v y="$sum_comp" -v k="$clouds" \
  'BEGIN { printf "| **mean** (%d scenes) | | | %.2f | **%.1f** | **%.1f** | %d clouds | %s | %s |\n", n, a / n, b / n, c / n, k,
           k ? sprintf("%.3f", x / k) : "–", k ? sprintf("%.3f", y / k) : "–" }' >> "$summary.tmp"
if [ "$temple" != 0 ]; then
  fixture=tests/fixtures/middlebury_temple
  "$lamvs" infer "$fixture" --model "$model" --out "$out/temple" --views "$nviews" --max-size 480x640 "${infer_flags[@]}" --quiet
  "$lamvs" fuse "$out/temple" --scene "$fixture" --method "$method" --quiet > "$out/temple_fuse.txt"
  "$lamvs" eval silhouette "$out/temple/middlebury_temple.ply" --scene "$fixture" > "$out/temple_silhouette.txt" 2>&1 || true
  {
    echo
    echo "temple (480x640, N' = $nviews, $method):"
    grep -o 'kept [0-9]* points' "$out/temple_fuse.txt" | head -1 || true
    cat "$out/temple_silhouette.txt"
  } >> "$summary.tmp"
  if "$lamvs" eval tracks --help > /dev/null 2>&1; then
    "$lamvs" eval tracks "$out/temple" --scene "$fixture" --colmap tests/fixtures/colmap_temple/sparse_txt > "$out/temple_tracks.txt" 2>&1 || true
    cat "$out/temple_tracks.txt" >> "$summary.tmp"
  fi
fi
if [ "$pictures" != 0 ]; then
  "$lamvs" demo --model "$model" --out "$out/demo" --quiet > "$out/demo.txt"
  cp "$out/demo/temple_panel.png" "$out/demo/temple_render.png" "$out/"
fi
mv "$summary.tmp" "$summary"
cat "$summary"

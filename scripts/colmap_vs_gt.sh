#!/usr/bin/env bash
# The temple through COLMAP's cameras against the temple through its ground-truth cameras
# (issue 12's last acceptance point), with lamvs's own import / infer / fuse / eval:
#   gt       the GT scene (tests/fixtures/middlebury_temple) as it is;
#   gt-crange  the GT cameras with the imported scene's depth ranges (moved to GT units by the
#            similarity's scale): isolates the depth-range rule;
#   colmap   the imported scene (tests/fixtures/colmap_temple/sparse_bin), its cloud scored
#            (a) in COLMAP's frame against its own cameras and (b) moved into the GT frame by the
#            similarity of `lamvs eval cams` (fitted to the camera centres, and to the cameras'
#            rays: `--fit rays`), against the GT cameras.
# All runs: N' = 5, input 288x384 (SIZE), dypcd_dtu (METHOD), silhouette scores at radius 1.
# Usage: scripts/colmap_vs_gt.sh MODEL.safetensors OUT_DIR   (needs target/release/lamvs)
set -euo pipefail
model=${1:?model safetensors}
out=${2:?output folder}
lamvs=${LAMVS:-target/release/lamvs}
size=${SIZE:-288x384}
method=${METHOD:-dypcd_dtu}
temple=tests/fixtures/middlebury_temple
mkdir -p "$out"
"$lamvs" import colmap tests/fixtures/colmap_temple/sparse_bin --images "$temple/images" \
  --out "$out/temple-colmap" --quiet
"$lamvs" eval cams "$out/temple-colmap" --gt "$temple" --sim3-out "$out/sim3.txt" \
  --json "$out/cams_eval.json" | grep "views, fit"
"$lamvs" eval cams "$out/temple-colmap" --gt "$temple" --fit rays --sim3-out "$out/sim3_rays.txt" \
  --json "$out/cams_eval_rays.json" | grep "views, fit"
# gt-crange: GT cams whose last line (the depth line) is the imported one times the scale.
scale=$(grep -v '^#' "$out/sim3.txt" | head -1)
rm -rf "$out/gt-crange" && cp -r "$temple" "$out/gt-crange"
for cam in "$out"/gt-crange/cams/*_cam.txt; do
  line=$(tail -1 "$out/temple-colmap/cams/$(basename "$cam")")
  scaled=$(echo "$line" | awk -v s="$scale" '{ printf "%.12g %.12g 192 %.12g", $1 * s, $2 * s, $4 * s }')
  { sed '$d' "$cam"; echo "$scaled"; } > "$cam.new" && mv "$cam.new" "$cam"
done
"$lamvs" infer "$temple" "$out/gt-crange" "$out/temple-colmap" --model "$model" --out "$out/infer" \
  --views 5 --max-size "$size" --quiet
for scene in "$temple" "$out/gt-crange" "$out/temple-colmap"; do
  "$lamvs" fuse "$out/infer" --scene "$scene" --method "$method" --quiet | grep kept
done
score() { "$lamvs" eval silhouette "$@" | grep 'silhouette precision'; }
echo "gt:            $(score "$out/infer/middlebury_temple.ply" --scene "$temple" --json "$out/gt.json")"
echo "gt-crange:     $(score "$out/infer/gt-crange.ply" --scene "$temple" --json "$out/gt-crange.json")"
echo "colmap frame:  $(score "$out/infer/temple-colmap.ply" --scene "$out/temple-colmap" \
  --masks "$temple/masks" --json "$out/colmap-own.json")"
echo "colmap -> gt:  $(score "$out/infer/temple-colmap.ply" --scene "$temple" --sim3 "$out/sim3.txt" \
  --json "$out/colmap-moved.json")"
echo "colmap -> gt (rays fit): $(score "$out/infer/temple-colmap.ply" --scene "$temple" \
  --sim3 "$out/sim3_rays.txt" --json "$out/colmap-moved-rays.json")"

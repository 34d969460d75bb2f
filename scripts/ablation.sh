#!/usr/bin/env bash
# The paper's ablation (SPEC §12.4) and flexible-views table (§12.6) at small scale, on lamvs's
# synthetic corpus, plus the preservation analysis (`lamvs analyze preservation`, §1.3 / §12.8).
#
# Three models are trained with the same budget (steps, corpus, seeds, recipe, threads); only the
# switch changes:
#   (a) --variance-baseline (early aggregation: a mean over the views, so view order and the
#       shuffle are irrelevant to it; the default --shuffle-views on stays)
#   (b) late aggregation, --shuffle-views off
#   (c) late aggregation, --shuffle-views on
#   (d) = the model of (c), fused with the improved filter FL = dypcd_dtu (SPEC §9.2) instead of
#       the plain dynamic filter dypcd (§9.3) that rows (a)-(c) use (SPEC §9.5, §12.4).
# Scored on held-out synthetic scenes (seeds TEST_SEED.., never used in training: training uses
# seeds SEED..SEED+SCENES+VAL_SCENES-1) with `lamvs infer` (N' = 5), `lamvs eval depth`,
# `lamvs fuse` and `lamvs eval cloud`; the flexible-views rows run model (c) with N' = 3, 5, 7, 9.
# Writes OUT/table.md (printed at the end), OUT/budget.txt (CPU seconds per step of the run) and
# the per-run folders. Stages whose outputs exist are skipped, so a stopped run can be continued.
#
# Usage: scripts/ablation.sh OUT_DIR      (needs target/release/lamvs; env overrides below)
# The run in docs/claims.md is the default: 80 steps of a 300-step plan per model at 64x96.
set -euo pipefail
out=${1:?output folder}
lamvs=${LAMVS:-target/release/lamvs}
steps=${STEPS:-300}            # planned optimiser steps per model (batch 1; the schedule spans them)
stop=${STOP_AFTER:-80}          # steps actually run (--stop-after: the same plan, cut short; 80 = one epoch)
size=${SIZE:-64x96}            # rendered training and test image size HxW
scenes=${SCENES:-10}           # training scenes (seeds SEED..)
cameras=${CAMERAS:-8}          # cameras per training scene (samples per scene per epoch)
val_scenes=${VAL_SCENES:-2}    # validation scenes (the seeds right after the training ones)
val_samples=${VAL_SAMPLES:-8}
seed=${SEED:-1000}             # first training scene seed
train_seed=${TRAIN_SEED:-0}    # master seed: init, order, shuffles
threads=${THREADS:-1}          # compute threads per training (the three train side by side)
test_seed=${TEST_SEED:-9100}
test_scenes=${TEST_SCENES:-3}
test_views=${TEST_VIEWS:-10}   # cameras per test scene (N' = 9 needs 8 sources + the reference)
until=${UNTIL:-all}            # "train": stop after training
models=${MODELS:-a b c}        # models to train in this invocation (the others must exist)
only=${ONLY:-}                 # e.g. "a c": score only these models' rows now, no table (the rest later)
mkdir -p "$out"
cpu="$out/cpu.tsv"             # user s, system s, wall s, label per command
timed() { local label=$1; shift; /usr/bin/time -a -o "$cpu" -f "%U	%S	%e	$label" "$@"; }

budget="$stop steps (of a $steps-step plan) x batch 1 per model, synth corpus $scenes scenes x $cameras cameras at $size (seeds $seed..), validation $val_scenes scenes / $val_samples samples, recipe dtu (N 5, D 48,32,8, L 192, lr 1e-3, step schedule over --max-steps), master seed $train_seed, $threads thread(s)"
echo "budget: $budget"

# ---- training: the three models, side by side, identical options but the switch ----
train() { # name, extra options...
  local name=$1; shift
  local dir="$out/train/$name"
  if [ -f "$dir/model.safetensors" ]; then return; fi
  case " $models " in *" $name "*) ;; *) return ;; esac
  rm -rf "$dir"
  timed "train $name" "$lamvs" train --layout synth --synth-scenes "$scenes" --synth-cameras "$cameras" \
    --synth-val-scenes "$val_scenes" --synth-seed "$seed" --synth-size "$size" --val-samples "$val_samples" \
    --recipe dtu --batch-size 1 --max-steps "$steps" --stop-after "$stop" --seed "$train_seed" --threads "$threads" \
    --out "$dir" --quiet "$@" > "$out/train_$name.txt" 2>&1
  timed "export $name" "$lamvs" export "$dir/checkpoints/last.ckpt" --out "$dir/model.safetensors" >> "$out/train_$name.txt"
}
mkdir -p "$out/train"
train a --variance-baseline &
train b --shuffle-views off &
train c &                         # --shuffle-views on is the default
wait
for m in ${only:-a b c}; do [ -f "$out/train/$m/model.safetensors" ] || { echo "training $m failed: $out/train_$m.txt"; exit 1; }; done
[ "$until" = train ] && { echo "stopped after training (UNTIL=train)"; exit 0; }

# ---- held-out test scenes: seeds never used in training ----
scene_dirs=()
for i in $(seq 0 $((test_scenes - 1))); do
  s=$((test_seed + i))
  raw="$out/test/s$s"
  [ -f "$raw/test/scan1/pair.txt" ] || timed "synth s$s" "$lamvs" synth --out "$raw" --preset rich --supersample 1 \
    --score-points 500 --seed "$s" --views "$test_views" --size "$size" --layouts test --quiet
  mkdir -p "$out/scenes"
  ln -sfn "$(cd "$raw/test/scan1" && pwd)" "$out/scenes/s$s"
  scene_dirs+=("$out/scenes/s$s")
done

# ---- inference, depth scores, fusion, cloud scores ----
infer() { # model, N', folder
  local m=$1 n=$2 dir=$3 extra=()
  [ "$m" = a ] && extra=(--variance-baseline)
  timed "infer $m N'=$n" "$lamvs" infer "${scene_dirs[@]}" --model "$out/train/$m/model.safetensors" --out "$dir" \
    --views "$n" --max-size "$size" --no-pictures --quiet "${extra[@]}" > /dev/null
  for sd in "${scene_dirs[@]}"; do
    "$lamvs" eval depth "$dir" --scene "$sd" --json "$dir/$(basename "$sd")/eval/depth.json" > /dev/null
  done
}
fuse() { # folder, method, tag, extra fuse options...
  local dir=$1 method=$2 tag=$3; shift 3
  for sd in "${scene_dirs[@]}"; do
    local name; name=$(basename "$sd")
    timed "fuse $dir $tag" "$lamvs" fuse "$dir" --scene "$sd" --method "$method" --no-render --quiet "$@" > "$dir/$name.$tag.fuse.txt"
    if [ -f "$dir/$name.ply" ]; then mv "$dir/$name.ply" "$dir/$name.$tag.ply"; else : > "$dir/$name.$tag.ply"; fi
    rm -f "$dir/$name.$tag.eval.json"
    "$lamvs" eval cloud "$dir/$name.$tag.ply" --gt "$sd/gt_points.ply" > "$dir/$name.$tag.cloud.txt" 2>&1 || true
  done
}
# Mean over the test scenes of a depth score: jq path under scene_mean.
depth_mean() { # folder, jq path
  local dir=$1 path=$2
  for sd in "${scene_dirs[@]}"; do cat "$dir/$(basename "$sd")/eval/depth.json"; done |
    jq -s "map(.scene_mean.$path) | add / length"
}
# Mean over the test scenes with a scored cloud of a cloud score; "–" when none.
cloud_mean() { # folder, tag, jq path
  local dir=$1 tag=$2 path=$3 files=()
  for sd in "${scene_dirs[@]}"; do
    local f="$dir/$(basename "$sd").$tag.eval.json"
    [ -f "$f" ] && files+=("$f")
  done
  # A cloud too small to score has null distances: it counts as no cloud.
  if [ ${#files[@]} -eq 0 ]; then echo "–"; else
    cat "${files[@]}" | jq -rs "[.[] | .$path | select(. != null)] | if length == 0 then \"–\" else add / length end"
  fi
}
points() { # folder, tag: points of all test scenes' clouds (the PLY header's vertex count)
  local dir=$1 tag=$2 total=0
  for sd in "${scene_dirs[@]}"; do
    local n; n=$(head -c 400 "$dir/$(basename "$sd").$tag.ply" | tr -d '\r' | awk '/^element vertex/ {print $3; exit}')
    total=$((total + ${n:-0}))
  done
  echo "$total"
}
# Preservation analysis (lamvs analyze preservation): late model [against a variance model].
analyze() { # late model [variance model]
  local m=$1 extra=()
  [ $# -gt 1 ] && extra=(--variance-model "$out/train/$2/model.safetensors")
  [ -f "$out/preservation_$m/preservation.json" ] && return
  timed "analyze $m" "$lamvs" analyze preservation --model "$out/train/$m/model.safetensors" "${extra[@]}" \
    --data "${scene_dirs[@]}" --out "$out/preservation_$m" --max-size "$size" --quiet > "$out/preservation_$m.md"
}
pipeline() { # model, N': infer, depth scores, the fusions the tables need
  local m=$1 n=$2 d="$out/infer/$1/n$2"
  [ -f "$d/done" ] && return
  infer "$m" "$n" "$d"
  if [ "$n" = 5 ]; then
    fuse "$d" dypcd dypcd
    fuse "$d" dypcd dypcd0 --conf 0 0 0
  fi
  if [ "$m" = c ]; then
    fuse "$d" dypcd_dtu dypcd_dtu
    fuse "$d" dypcd_dtu dypcd_dtu0 --conf 0 0 0 --src-conf 0
  fi
  touch "$d/done"
}
# Side by side: on a loaded machine each process gets a share; the CPU time is the same.
want() { case " ${only:-a b c} " in *" $1 "*) return 0 ;; *) return 1 ;; esac; }
want a && pipeline a 5 &
want b && pipeline b 5 &
want c && { pipeline c 5 & pipeline c 3 & pipeline c 7 & pipeline c 9 & }
want a && want c && analyze c a &
want b && analyze b &
wait
[ -n "$only" ] && { echo "scored ${only} (ONLY); run again without ONLY for the rest and the table"; exit 0; }
for m in "a 5" "b 5" "c 5" "c 3" "c 7" "c 9"; do
  set -- $m; [ -f "$out/infer/$1/n$2/done" ] || { echo "inference of model $1 with N' = $2 failed"; exit 1; }
done


# ---- the table ----
f3() { [ "$1" = "–" ] && echo "–" || printf "%.3f" "$1"; }
f1p() { [ "$1" = "–" ] && echo "–" || awk -v v="$1" 'BEGIN { printf "%.1f", 100 * v }'; }
row() { # label, folder, cloud tag, paper acc, comp, overall
  local dir=$2 tag=$3
  echo "| $1 | $(f3 "$(depth_mean "$dir" intervals.abs_error)") | $(f1p "$(depth_mean "$dir" intervals.thres2)") | $(f1p "$(depth_mean "$dir" intervals.thres8)") | $(points "$dir" "$tag") | $(f3 "$(cloud_mean "$dir" "$tag" accuracy.mean)") | $(f3 "$(cloud_mean "$dir" "$tag" completeness.mean)") | $(f3 "$(cloud_mean "$dir" "$tag" overall)") | $(points "$dir" "${tag}0") | $(f3 "$(cloud_mean "$dir" "${tag}0" overall)") | $4 / $5 / $6 |"
}
val_last() { # model: the last validation row's loss and stage-3 abs error in intervals
  tail -1 "$out/train/$1/val.jsonl" | jq -r '"step \(.step): loss \(.loss * 1000 | round / 1000), abs \(.abs_iv3 * 100 | round / 100) iv"'
}
sum_cpu() { awk -F'\t' '{ u += $1; s += $2 } END { printf "%.2f", (u + s) / 3600 }' "$cpu"; }
{
  echo "## Ablation at small scale (SPEC §12.4), $test_scenes held-out synthetic scenes (seeds $test_seed..), N' = 5"
  echo
  echo "Budget: $budget. CPU time of everything in $cpu: $(sum_cpu) h."
  echo
  echo "| row | depth abs (iv) | >2 iv % | >8 iv % | points | acc. | comp. | overall | points (conf 0) | overall (conf 0) | paper acc. / comp. / overall (mm, DTU) |"
  echo "|---|---|---|---|---|---|---|---|---|---|---|"
  row "(a) variance, dypcd" "$out/infer/a/n5" dypcd 0.351 0.339 0.345
  row "(b) LA, dypcd" "$out/infer/b/n5" dypcd 0.368 0.253 0.311
  row "(c) LA + VS, dypcd" "$out/infer/c/n5" dypcd 0.363 0.246 0.305
  row "(d) LA + VS + FL (dypcd_dtu)" "$out/infer/c/n5" dypcd_dtu 0.335 0.258 0.297
  echo
  echo "Validation at the end of training: (a) $(val_last a); (b) $(val_last b); (c) $(val_last c)."
  echo
  echo "## Flexible test views (SPEC §5.4, §12.6): model (c), trained with N_t = 5, fused with dypcd_dtu"
  echo
  echo "| N' | depth abs (iv) | >2 iv % | >8 iv % | points | overall | points (conf 0) | overall (conf 0) | paper overall (mm, DTU) |"
  echo "|---|---|---|---|---|---|---|---|---|"
  for n in 3 5 7 9; do
    d="$out/infer/c/n$n"
    paper=$(case $n in 3) echo 0.330;; 5) echo 0.312;; 7) echo 0.313;; 9) echo 0.314;; esac)
    echo "| $n | $(f3 "$(depth_mean "$d" intervals.abs_error)") | $(f1p "$(depth_mean "$d" intervals.thres2)") | $(f1p "$(depth_mean "$d" intervals.thres8)") | $(points "$d" dypcd_dtu) | $(f3 "$(cloud_mean "$d" dypcd_dtu overall)") | $(points "$d" dypcd_dtu0) | $(f3 "$(cloud_mean "$d" dypcd_dtu0 overall)") | $paper |"
  done
  echo
  echo "## Preservation (lamvs analyze preservation, N' = 5, all reference views of the test scenes)"
  echo
  echo "Late model (c) against the variance model (a):"
  echo
  grep '^|' "$out/preservation_c.md"
  echo
  echo "Late model (b) against the variance model (a):"
  echo
  grep '^|' "$out/preservation_b.md"
  echo
  echo "depth abs: mean |error| in hypothesis intervals of the test scenes (mean over scenes of the per-view mean); >k iv: share of GT pixels off by more than k intervals; points: fused points over all test scenes; acc. / comp. / overall: DTU-style mean distances in scene units (eval cloud defaults: thinning 0.2, outliers >= 20), mean over the scenes with a cloud, – when no scene has one; conf 0: the same filter with its photometric thresholds at 0 (--conf 0 0 0, and --src-conf 0 for dypcd_dtu), so only the geometric checks remain."
} > "$out/table.md"
cat "$out/table.md"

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
set -euo pipefail
out=${1:?output folder}
lamvs=${LAMVS:-target/release/lamvs}
steps=${STEPS:-300}            # planned optimiser steps per model (batch 1; the schedule spans them)
stop=${STOP_AFTER:-$steps}      # steps actually run (--stop-after: the same plan, cut short)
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
for m in a b c; do [ -f "$out/train/$m/model.safetensors" ] || { echo "training $m failed: $out/train_$m.txt"; exit 1; }; done
[ "$until" = train ] && { echo "stopped after training (UNTIL=train)"; exit 0; }

#!/usr/bin/env bash
# The paper's claims (SPEC §12.4-12.6, §12.8) at a budget where the models see: a late-aggregation
# model and a variance (early-aggregation) baseline trained alike (docs/claims.md), scored with
# the same commands by scripts/eval_holdout.sh:
#   * the ablation rows: each model fused with the plain dynamic filter dypcd (SPEC §9.3) and with
#     the improved filter FL = dypcd_dtu (§9.2), N' = 5, on the 10 held-out synthetic scenes and
#     the temple (fusion reuses one inference per model);
#   * the paired per-scene differences late - variance with a 95 % confidence interval (Student t
#     over the scenes), so a difference can be told from the spread between scenes;
#   * `lamvs analyze preservation` of both on the first PRES_SEEDS scenes;
#   * the flexible-views table: BEST (default the late model) at N' = 3, 5, 7, 9, dypcd_dtu.
# Writes OUT/claims.md (printed at the end) and one eval_holdout folder per row. Rows whose
# summary.md exists are skipped, so a stopped run can be continued.
#
# Usage: scripts/claims_budget.sh LATE.safetensors VARIANCE.safetensors OUT_DIR
# Environment (all optional):
#   LAMVS=path/to/lamvs          the binary (default target/release/lamvs)
#   BEST=MODEL.safetensors       the late model of the flexible-views table (default LATE)
#   VIEW_COUNTS="3 5 7 9"        N' of that table
#   PRES_SEEDS="9000 9001 9002 9003"  held-out scenes of the preservation analysis
#   NOSHUFFLE=MODEL.safetensors  the late model trained alike with --shuffle-views off: row (b)
#                                of the ablation and the view-shuffle differences (c) - (b)
#   TRAIN_LOGS="LATE.jsonl VARIANCE.jsonl [NOSHUFFLE.jsonl]" WINDOW="1501 2000"
#                                the two runs' train.jsonl: their training figures over the steps of
#                                WINDOW, paired step by step (runs with the same seed see the same
#                                sample at every step)
#   SEEDS, PRESET, RIG, SIZE, VIEWS: passed to scripts/eval_holdout.sh (its defaults otherwise)
set -euo pipefail
late=${1:?late-aggregation model safetensors}
variance=${2:?variance-baseline model safetensors}
out=${3:?output folder}
lamvs=${LAMVS:-target/release/lamvs}
best=${BEST:-$late}
view_counts=${VIEW_COUNTS:-3 5 7 9}
pres_seeds=${PRES_SEEDS:-9000 9001 9002 9003}
here=$(cd "$(dirname "$0")" && pwd)
mkdir -p "$out"
export LAMVS="$lamvs"

# score NAME MODEL NVIEWS METHOD [INFER_FLAGS]: one eval_holdout row into OUT/NAME.
score() {
  local name=$1 model=$2 n=$3 method=$4 flags=${5:-}
  [ -f "$out/$name/summary.md" ] && return
  NVIEWS=$n METHOD=$method INFER_FLAGS=$flags "$here/eval_holdout.sh" "$model" "$out/$name" > "$out/$name.log" 2>&1
}
# refuse FROM NAME ...: the same inference fused with another filter (the depth maps are copied,
# so `lamvs infer` finds every view complete and only fusion and scoring run again).
refuse() {
  local from=$1 name=$2
  [ -f "$out/$name/summary.md" ] && return
  mkdir -p "$out/$name"
  cp -r "$out/$from/synth" "$out/$from/temple" "$out/$name/"
  shift 2
  score "$name" "$@"
}

score late_dypcd_dtu "$late" 5 dypcd_dtu
refuse late_dypcd_dtu late_dypcd "$late" 5 dypcd
[ -n "${NOSHUFFLE:-}" ] && score noshuffle_dypcd "$NOSHUFFLE" 5 dypcd
score variance_dypcd_dtu "$variance" 5 dypcd_dtu --variance-baseline
refuse variance_dypcd_dtu variance_dypcd "$variance" 5 dypcd --variance-baseline
for n in $view_counts; do
  if [ "$n" = 5 ] && [ "$best" = "$late" ]; then continue; fi
  score "best_n$n" "$best" "$n" dypcd_dtu
done

if [ ! -f "$out/preservation/preservation.json" ]; then
  scenes=()
  for s in $pres_seeds; do scenes+=("$out/late_dypcd_dtu/synth/s$s/test/scan1"); done
  "$lamvs" analyze preservation --model "$late" --variance-model "$variance" --data "${scenes[@]}" \
    --out "$out/preservation" --max-size "${SIZE:-256x320}" --quiet > "$out/preservation.md"
fi

# train_paired KEY LABEL A B: mean over WINDOW's steps of A - B (indices into TRAIN_LOGS) of a
# train.jsonl figure.
train_paired() {
  local key=$1 label=$2 from to logs
  read -r from to <<< "${WINDOW:-1501 2000}"
  read -r -a logs <<< "$TRAIN_LOGS"
  logs=("${logs[$3]}" "${logs[$4]}")
  awk -v key="\"$key\":" -v from="$from" -v to="$to" -v label="$label" '
    function value(line, k,   i, rest) { i = index(line, k); if (!i) return ""; rest = substr(line, i + length(k)); sub(/[,}].*/, "", rest); return rest }
    { step = value($0, "\"step\":") + 0; if (step < from || step > to) next
      v = value($0, key); if (v == "") next
      if (FNR == NR) a[step] = v; else if (step in a) { d[++n] = a[step] - v; s += a[step] - v; if (a[step] + 0 < v + 0) wins++ } }
    END { if (n < 2) { printf "| %s | – | – | – |\n", label; exit }
          m = s / n; for (i = 1; i <= n; i++) q += (d[i] - m) ^ 2; h = 1.96 * sqrt(q / (n - 1)) / sqrt(n)
          printf "| %s | %+.4f | [%+.4f, %+.4f] | %d of %d |\n", label, m, m - h, m + h, wins, n }' "${logs[0]}" "${logs[1]}"
}

# ---- the tables ----
rows() { grep -E '^\| [0-9]+ \|' "$out/$1/summary.md"; }   # per-scene rows of a summary
mean_row() { grep -F '**mean**' "$out/$1/summary.md"; }
temple() { # "precision / completeness" of a row's temple run, or "–"
  awk '/silhouette precision/ { for (i = 1; i <= NF; i++) { if ($i == "precision") p = $(i + 1); if ($i == "completeness") c = $(i + 1) }
       printf "%.1f / %.1f %%", p, c; found = 1 } END { if (!found) printf "–" }' "$out/$1/summary.md"
}
ablation_row() { # label name: the mean row's figures, the fused points summed over the scenes
  local points
  points=$(rows "$2" | awk -F'|' '{ s += $8 } END { print s + 0 }')
  mean_row "$2" | awk -F'|' -v label="$1" -v t="$(temple "$2")" -v p="$points" \
    '{ gsub(/\*/, ""); printf "| %s |%s|%s|%s| %d |%s|%s| %s |\n", label, $5, $6, $7, p, $9, $10, t }'
}
# paired NAME_A NAME_B COLUMN LABEL: mean of A - B over the scenes, its 95 % CI, and how many
# scenes favour A (lower is better for every column used here). COLUMN counts the summary's
# columns from 0 (seed); in the pasted line A's column c is field c + 1, B's field c + 12.
paired() {
  paste -d'|' <(rows "$1") <(rows "$2") | awk -F'|' -v col="$3" -v label="$4" '
    BEGIN { split("12.706 4.303 3.182 2.776 2.571 2.447 2.365 2.306 2.262 2.228 2.201 2.179 2.160 2.145 2.131 2.120 2.110 2.101 2.093 2.086", t, " ") }
    { a = $(col + 1); b = $(col + 12); gsub(/ /, "", a); gsub(/ /, "", b)
      if (a == "–" || b == "–" || a == "" || b == "") next
      d[++n] = a - b; s += a - b; if (a + 0 < b + 0) wins++ }
    END { if (n < 2) { printf "| %s | – | – | – |\n", label; exit }
          m = s / n; for (i = 1; i <= n; i++) v += (d[i] - m) ^ 2; sd = sqrt(v / (n - 1))
          q = (n - 1 <= 20) ? t[n - 1] : 1.96; h = q * sd / sqrt(n)
          printf "| %s | %+.3f | [%+.3f, %+.3f] | %d of %d |\n", label, m, m - h, m + h, wins, n }'
}

{
  echo "# The claims at this budget"
  echo
  echo "late: $late; variance: $variance; flexible views: $best"
  echo
  echo "## Ablation: held-out synthetic scenes (mean over scenes) and the temple, N' = 5"
  echo
  echo "| row | abs (iv) | > 2 iv % | > 8 iv % | points | accuracy | completeness | temple precision / completeness |"
  echo "|---|---|---|---|---|---|---|---|"
  ablation_row "(a) variance, dypcd" variance_dypcd
  [ -n "${NOSHUFFLE:-}" ] && ablation_row "(b) late, no view shuffle, dypcd" noshuffle_dypcd
  ablation_row "(c) late, dypcd" late_dypcd
  ablation_row "variance, dypcd_dtu" variance_dypcd_dtu
  ablation_row "(d) late, dypcd_dtu (FL)" late_dypcd_dtu
  echo
  echo "## Late - variance, paired over the held-out scenes (dypcd_dtu; 95 % CI, Student t)"
  echo
  echo "| figure | mean difference | 95 % CI | scenes where late is lower |"
  echo "|---|---|---|---|"
  paired late_dypcd_dtu variance_dypcd_dtu 4 "abs (iv)"
  paired late_dypcd_dtu variance_dypcd_dtu 5 "> 2 iv %"
  paired late_dypcd_dtu variance_dypcd_dtu 6 "> 8 iv %"
  paired late_dypcd_dtu variance_dypcd_dtu 8 "cloud accuracy"
  paired late_dypcd_dtu variance_dypcd_dtu 9 "cloud completeness"
  echo
  if [ -n "${TRAIN_LOGS:-}" ]; then
    echo "## Late - variance on the training samples, steps ${WINDOW:-1501 2000}, paired step by step (95 % CI, normal)"
    echo
    echo "| figure (final stage) | mean difference | 95 % CI | steps where late is lower |"
    echo "|---|---|---|---|"
    train_paired abs_iv3 "abs (iv)" 0 1
    train_paired thres2_iv "share > 2 iv" 0 1
    train_paired thres8_iv "share > 8 iv" 0 1
    echo
  fi
  if [ -n "${NOSHUFFLE:-}" ]; then
    echo "## View shuffle: (c) - (b), paired over the held-out scenes (dypcd; 95 % CI, Student t)"
    echo
    echo "| figure | mean difference | 95 % CI | scenes where (c) is lower |"
    echo "|---|---|---|---|"
    paired late_dypcd noshuffle_dypcd 4 "abs (iv)"
    paired late_dypcd noshuffle_dypcd 5 "> 2 iv %"
    paired late_dypcd noshuffle_dypcd 6 "> 8 iv %"
    paired late_dypcd noshuffle_dypcd 8 "cloud accuracy"
    paired late_dypcd noshuffle_dypcd 9 "cloud completeness"
    echo
    if [ "$(wc -w <<< "${TRAIN_LOGS:-}")" -ge 3 ]; then
      echo "## View shuffle on the training samples, (c) - (b), steps ${WINDOW:-1501 2000}, paired step by step"
      echo
      echo "| figure (final stage) | mean difference | 95 % CI | steps where (c) is lower |"
      echo "|---|---|---|---|"
      train_paired abs_iv3 "abs (iv)" 0 2
      train_paired thres2_iv "share > 2 iv" 0 2
      train_paired thres8_iv "share > 8 iv" 0 2
      echo
    fi
  fi
  echo "## FL: dypcd_dtu - dypcd on the same depth maps, paired over the held-out scenes"
  echo
  echo "| model, figure | mean difference | 95 % CI | scenes where dypcd_dtu is lower |"
  echo "|---|---|---|---|"
  paired late_dypcd_dtu late_dypcd 8 "late, cloud accuracy"
  paired late_dypcd_dtu late_dypcd 9 "late, cloud completeness"
  paired variance_dypcd_dtu variance_dypcd 8 "variance, cloud accuracy"
  paired variance_dypcd_dtu variance_dypcd 9 "variance, cloud completeness"
  echo
  echo "## Per scene (dypcd_dtu): late | variance"
  echo
  echo "| seed | rig | late abs | late > 2 % | late > 8 % | late acc / comp | variance abs | variance > 2 % | variance > 8 % | variance acc / comp |"
  echo "|---|---|---|---|---|---|---|---|---|---|"
  paste -d'|' <(rows late_dypcd_dtu) <(rows variance_dypcd_dtu) | awk -F'|' \
    '{ printf "| %s | %s | %s | %s | %s | %s / %s | %s | %s | %s | %s / %s |\n", $2, $4, $5, $6, $7, $9, $10, $16, $17, $18, $20, $21 }' | tr -s ' '
  echo
  echo "## Flexible views: $(basename "$best"), dypcd_dtu"
  echo
  echo "| N' | abs (iv) | > 2 iv % | > 8 iv % | points | accuracy | completeness | temple precision / completeness |"
  echo "|---|---|---|---|---|---|---|---|"
  for n in $view_counts; do
    name="best_n$n"
    [ "$n" = 5 ] && [ "$best" = "$late" ] && name=late_dypcd_dtu
    ablation_row "$n" "$name"
  done
  echo
  echo "## Preservation (lamvs analyze preservation, N' = 5, seeds $pres_seeds)"
  echo
  grep '^|' "$out/preservation.md"
} > "$out/claims.md.tmp"
mv "$out/claims.md.tmp" "$out/claims.md"
cat "$out/claims.md"

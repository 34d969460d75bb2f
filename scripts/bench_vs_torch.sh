#!/usr/bin/env bash
# lamvs vs PyTorch CPU, alternating in one run: for every case, `lamvs bench`
# and the reference `bench_torch.py` run one after the other (same case, same
# thread count, same warm-up / repeat counts), each under the benchmark lock;
# then a table of medians and ratios (PyTorch time / lamvs time, so > 1 means
# lamvs is faster; peak RSS lamvs / PyTorch, so < 1 means lamvs uses less).
# Both sides run with --parts: infer cases split one extra eval pass per part
# (lamvs: the model's part timers; PyTorch: bench_torch.py's module hooks),
# train cases one extra train step, forward and backward per part (lamvs:
# part timers + autograd node tags; PyTorch: scripts/torch_parts.py, which
# imports bench_torch.py's model and timed step and hooks the autograd nodes).
# Per case a parts table follows: seconds of each side, PyTorch / lamvs, and
# lamvs's GFLOP/s with its share of the FMA peak lamvs measured.
#
#   scripts/bench_vs_torch.sh [-t THREADS] [-r REPEATS] [-w WARMUP] [-o OUT.jsonl]
#                             [-p BENCH_TORCH_PY] [-l LAMVS_BIN] [CASE...]
#   CASE: micro | infer:HxW | train:HxW   (default: micro infer:512x640 train:128x160)
#
# bench_torch.py defaults to the repository's reference/bench_torch.py (needs
# `pip install torch safetensors numpy`, reference/README.md); torch_parts.py
# (train cases) imports it from the same folder.
# Environment: BENCH_LOCK (lock file; default /tmp/lamvs_bench.lock),
# WAIT_IDLE (seconds each runner may wait for a quiet machine; default 20),
# VIEWS (default 5). This is a benchmark, not a test: it asserts nothing.
set -euo pipefail
REPO=$(cd "$(dirname "$0")/.." && pwd)
THREADS=2 REPEATS=3 WARMUP=1 OUT="" TORCH_PY="$REPO/reference/bench_torch.py"
LAMVS="$REPO/target/release/lamvs"
while getopts "t:r:w:o:p:l:" opt; do
  case $opt in
    t) THREADS=$OPTARG ;; r) REPEATS=$OPTARG ;; w) WARMUP=$OPTARG ;;
    o) OUT=$OPTARG ;; p) TORCH_PY=$OPTARG ;; l) LAMVS=$OPTARG ;;
    *) sed -n 2,25p "$0"; exit 2 ;;
  esac
done
shift $((OPTIND - 1))
CASES=("$@"); [ ${#CASES[@]} -gt 0 ] || CASES=(micro infer:512x640 train:128x160)
LOCK=${BENCH_LOCK:-/tmp/lamvs_bench.lock}
WAIT_IDLE=${WAIT_IDLE:-20}
VIEWS=${VIEWS:-5}
[ -n "$OUT" ] || OUT=$(mktemp /tmp/bench_vs_torch.XXXXXX.jsonl)
[ -x "$LAMVS" ] || (cd "$REPO" && cargo build --release -p mvs --bin lamvs)
[ -f "$TORCH_PY" ] || { echo "bench_torch.py not found: $TORCH_PY" >&2; exit 2; }
export RAYON_NUM_THREADS=$THREADS MATMUL_NUM_THREADS=$THREADS OMP_NUM_THREADS=$THREADS

echo "# $(date -u +%FT%TZ) threads=$THREADS warmup=$WARMUP repeats=$REPEATS views=$VIEWS lock=$LOCK" >&2
echo "# loadavg at start: $(cut -d' ' -f1-3 /proc/loadavg)" >&2
for c in "${CASES[@]}"; do
  kind=${c%%:*}; size=${c#*:}
  if [ "$kind" = micro ]; then
    L=(micro --wait-idle "$WAIT_IDLE"); T=(--case micro --wait-idle "$WAIT_IDLE")
  else
    extra=(--parts)
    L=("$kind" --size "$size" --views "$VIEWS" --warmup "$WARMUP" --repeats "$REPEATS" --wait-idle "$WAIT_IDLE" "${extra[@]}")
    T=(--case "$kind" --size "$size" --views "$VIEWS" --warmup "$WARMUP" --reps "$REPEATS" --wait-idle "$WAIT_IDLE" "${extra[@]}")
  fi
  echo "== $c: lamvs (load $(cut -d' ' -f1 /proc/loadavg))" >&2
  flock "$LOCK" "$LAMVS" bench "${L[@]}" --json "$OUT" > /dev/null
  echo "== $c: pytorch (load $(cut -d' ' -f1 /proc/loadavg))" >&2
  if [ "$kind" = train ]; then
    # torch_parts.py: bench_torch.py's timed step, then one step split per part.
    T=(--size "$size" --views "$VIEWS" --warmup "$WARMUP" --reps "$REPEATS" --wait-idle "$WAIT_IDLE" --ref "$(dirname "$TORCH_PY")")
    flock "$LOCK" python3 "$REPO/scripts/torch_parts.py" "${T[@]}" --threads "$THREADS" --json "$OUT" > /dev/null
  else
    flock "$LOCK" python3 "$TORCH_PY" "${T[@]}" --threads "$THREADS" --json "$OUT" > /dev/null
  fi
done
echo "# records: $OUT" >&2

python3 - "$OUT" <<'PY'
import json, sys
recs = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
pairs = {}
for r in recs:
    key = (r["case"], r.get("size", ""), r.get("views", ""))
    pairs.setdefault(key, {})["lamvs" if r.get("impl") == "lamvs" else "torch"] = r
def f(x, fmt="%.3f"):
    return "–" if x is None else fmt % x
def ratio(a, b):
    return a / b if a is not None and b else None
PARTS = ["featurenet"] + ["cost_construction_stage%d" % s for s in (1, 2, 3)] + [
    "costregnet_stage%d" % s for s in (1, 2, 3)]
def parts_table(case, size, l, t, threads):
    """Per part: seconds of each side, PyTorch / lamvs, lamvs GFLOP/s and % of its FMA peak
    (measured by lamvs on all its threads)."""
    peak_n = l.get("fma_peak_gflops", {}).get(str(threads))
    lp, tp = l.get("parts_s", {}), dict(t.get("parts_s", {}))
    if case == "train":
        lb, tb = l.get("parts_backward_s", {}), t.get("parts_backward_s", {})
        ls, ts = l.get("parts_step_s", {}), t.get("parts_step_s", {})
        lg = l.get("parts_step_gflops_per_s", {})
        print("\n  parts of one train step (%s): seconds forward / backward / step; speed-up = PyTorch / lamvs;"
              " lamvs GFLOP/s of the step (FMA peak %s GFLOP/s)\n" % (size, f(peak_n, "%.1f")))
        print("| part | lamvs fwd | lamvs bwd | lamvs step | PyTorch fwd | PyTorch bwd | PyTorch step | speed-up fwd | bwd | step | lamvs GFLOP/s | % peak |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|")
        for k in PARTS + ["rest", "total"]:
            lf = ls.get(k) - lb.get(k, 0) if ls.get(k) is not None else None
            tf = ts.get(k) - tb.get(k, 0) if ts.get(k) is not None else None
            g = lg.get(k)
            print("| %s | %s | %s | %s | %s | %s | %s | %s | %s | **%s×** | %s | %s |" % (
                k, f(lf), f(lb.get(k)), f(ls.get(k)), f(tf), f(tb.get(k)), f(ts.get(k)),
                f(ratio(tf, lf), "%.2f"), f(ratio(tb.get(k), lb.get(k)), "%.2f"),
                f(ratio(ts.get(k), ls.get(k)), "%.2f"), f(g, "%.1f"),
                f(100 * g / peak_n if g and peak_n else None, "%.0f%%")))
    else:
        cc = tp.pop("cost_construction", None)
        lg = l.get("parts_gflops_per_s", {})
        print("\n  parts of one eval pass (%s): seconds; speed-up = PyTorch / lamvs; lamvs GFLOP/s"
              " (FMA peak %s GFLOP/s)\n" % (size, f(peak_n, "%.1f")))
        print("| part | lamvs s | PyTorch s | speed-up | lamvs GFLOP/s | % peak |")
        print("|---|---|---|---|---|---|")
        rows = [(k, lp.get(k), tp.get(k), lg.get(k)) for k in PARTS]
        if cc is not None:  # bench_torch.py times the three stages' cost construction as one
            lcc = sum(lp.get(k, 0) for k in PARTS if k.startswith("cost_construction"))
            rows.append(("cost_construction (all stages)", lcc, cc, None))
        rows += [(k, lp.get(k), tp.get(k), lg.get(k)) for k in ("rest", "total")]
        for k, a, b, g in rows:
            print("| %s | %s | %s | **%s×** | %s | %s |" % (
                k, f(a), f(b), f(ratio(b, a), "%.2f"), f(g, "%.1f"),
                f(100 * g / peak_n if g and peak_n else None, "%.0f%%")))
    print()
print("| case | size | lamvs median [min–max] | PyTorch median [min–max] | speed-up (torch/lamvs) | peak RSS lamvs / torch (MiB) | RSS ratio | load (start) |")
print("|---|---|---|---|---|---|---|---|")
micro = []
for (case, size, views), p in pairs.items():
    if case == "micro":
        micro.append(p); continue
    l, t = p.get("lamvs", {}).get("result", {}), p.get("torch", {}).get("result", {})
    lm, tm = l.get("median_s"), t.get("median_s")
    lr, tr = l.get("peak_rss_mib"), t.get("peak_rss_mib")
    load = p.get("lamvs", {}).get("loadavg_start", [None])[0]
    print("| %s | %s ×%s | %s s [%s–%s] | %s s [%s–%s] | **%s×** | %s / %s | %s | %s |" % (
        case, size, views, f(lm), f(l.get("min_s")), f(l.get("max_s")), f(tm), f(t.get("min_s")),
        f(t.get("max_s")), f(tm / lm if lm and tm else None, "%.2f"), f(lr, "%.0f"), f(tr, "%.0f"),
        f(lr / tr if lr and tr else None, "%.2f"), f(load, "%.2f")))
    if "parts_s" in l or "parts_s" in t:
        parts_table(case, size, l, t, p.get("lamvs", {}).get("threads"))
for p in micro:
    l, t = p.get("lamvs", {}).get("result", {}), p.get("torch", {}).get("result", {})
    print("\n| kernel | lamvs ms | lamvs GFLOP/s | PyTorch ms | PyTorch GFLOP/s | speed (torch ms / lamvs ms) |")
    print("|---|---|---|---|---|---|")
    for name, lv in l.items():
        if not isinstance(lv, dict):
            continue
        tv = t.get(name, {}) if isinstance(t.get(name), dict) else {}
        if name.startswith("cost_volume") and "fwd+bwd" not in name:
            g = t.get("grid_sample bilinear (1,32,128,160) x 48 planes fwd", {})
            c = t.get("Conv3d 32->1 k3 p1 fwd (1,32,48,128,160)", {})
            if g and c:
                tv = {"median_ms": g["median_ms"] + c["median_ms"], "note": "grid_sample + conv3d (mul excluded)"}
        lm, tm = lv.get("median_ms"), tv.get("median_ms")
        print("| %s%s | %s | %s | %s | %s | %s |" % (
            name, " (torch: %s)" % tv["note"] if "note" in tv else "", f(lm, "%.2f"),
            f(lv.get("gflops_per_s"), "%.1f"), f(tm, "%.2f"), f(tv.get("gflops_per_s"), "%.1f"),
            f(tm / lm if lm and tm else None, "%.2f")))
PY

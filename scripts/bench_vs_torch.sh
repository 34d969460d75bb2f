#!/usr/bin/env bash
# lamvs vs PyTorch CPU, alternating in one run: for every case, `lamvs bench`
# and the reference `bench_torch.py` run one after the other (same case, same
# thread count, same warm-up / repeat counts), each under the benchmark lock;
# then a table of medians and ratios (PyTorch time / lamvs time, so > 1 means
# lamvs is faster; peak RSS lamvs / PyTorch, so < 1 means lamvs uses less).
#
#   scripts/bench_vs_torch.sh [-t THREADS] [-r REPEATS] [-w WARMUP] [-o OUT.jsonl]
#                             [-p BENCH_TORCH_PY] [-l LAMVS_BIN] [CASE...]
#   CASE: micro | infer:HxW | train:HxW   (default: micro infer:512x640 train:128x160)
#
# bench_torch.py defaults to ../shared/ref/bench_torch.py relative to the repo.
# Environment: BENCH_LOCK (lock file; default /tmp/lamvs_bench.lock),
# WAIT_IDLE (seconds each runner may wait for a quiet machine; default 20),
# VIEWS (default 5). This is a benchmark, not a test: it asserts nothing.
set -euo pipefail
REPO=$(cd "$(dirname "$0")/.." && pwd)
THREADS=2 REPEATS=3 WARMUP=1 OUT="" TORCH_PY="$REPO/../shared/ref/bench_torch.py"
LAMVS="$REPO/target/release/lamvs"
while getopts "t:r:w:o:p:l:" opt; do
  case $opt in
    t) THREADS=$OPTARG ;; r) REPEATS=$OPTARG ;; w) WARMUP=$OPTARG ;;
    o) OUT=$OPTARG ;; p) TORCH_PY=$OPTARG ;; l) LAMVS=$OPTARG ;;
    *) sed -n 2,16p "$0"; exit 2 ;;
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
    extra=(--parts)  # bench_torch.py splits inference only; lamvs also train steps
    L=("$kind" --size "$size" --views "$VIEWS" --warmup "$WARMUP" --repeats "$REPEATS" --wait-idle "$WAIT_IDLE" "${extra[@]}")
    T=(--case "$kind" --size "$size" --views "$VIEWS" --warmup "$WARMUP" --reps "$REPEATS" --wait-idle "$WAIT_IDLE" "${extra[@]}")
  fi
  echo "== $c: lamvs (load $(cut -d' ' -f1 /proc/loadavg))" >&2
  flock "$LOCK" "$LAMVS" bench "${L[@]}" --json "$OUT" > /dev/null
  echo "== $c: pytorch (load $(cut -d' ' -f1 /proc/loadavg))" >&2
  flock "$LOCK" python3 "$TORCH_PY" "${T[@]}" --threads "$THREADS" --json "$OUT" > /dev/null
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
        lp, tp = l.get("parts_s", {}), t.get("parts_s", {})
        tp = dict(tp); cc = tp.pop("cost_construction", None)
        lg, peak = l.get("parts_gflops_per_s", {}), l.get("fma_peak_gflops", {})
        print("\n  parts (%s %s): lamvs vs PyTorch, seconds; lamvs GFLOP/s (FMA peak %s)" % (case, size, peak))
        for k in sorted(set(lp) | set(tp)):
            print("    %-28s %8s %8s %9s" % (k, f(lp.get(k)), f(tp.get(k)), f(lg.get(k), "%.1f")))
        if cc is not None:
            print("    %-28s %8s %8s" % ("cost_construction (all)",
                  f(sum(v for k, v in lp.items() if k.startswith("cost_construction"))), f(cc)))
        print()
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

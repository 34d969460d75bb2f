#!/usr/bin/env bash
# The input rule (docs/reliability.md, "the input rule"): in the reader modules no `unwrap()` /
# `expect(` outside `#[cfg(test)]`, except on a value the code built itself,
# marked `// invariant: why` on that line or the line before. Exit 1 lists offenders.
set -euo pipefail
cd "$(dirname "$0")/.."
files=$(ls mvs/src/io/*.rs mvs/src/import/*.rs mvs/src/import/colmap/*.rs mvs/src/data/*.rs mvs/src/golden/case.rs \
  mvs/src/infer/settings.rs mvs/src/infer/plan.rs mvs/src/eval/depth.rs mvs/src/eval/tracks.rs mvs/src/check.rs \
  mvs/src/reconstruct/*.rs mvs/src/eval/align.rs \
  layers/src/safetensors.rs layers/src/npy.rs layers/src/checkpoint.rs layers/src/torch/*.rs)
bad=$(awk '
  FNR == 1 { in_test = 0; prev = "" }
  /^#\[cfg\(test\)\]/ { in_test = 1 }
  !in_test && /(\.unwrap\(\)|\.expect\(")/ && $0 !~ /^[[:space:]]*\/\// \
    && $0 !~ /invariant:/ && prev !~ /invariant:/ { print FILENAME ":" FNR ": " $0 }
  { prev = $0 }
' $files)
if [ -n "$bad" ]; then
  echo "unwrap/expect on possibly-input values (mark a real invariant with '// invariant: ...'):"
  echo "$bad"
  exit 1
fi
echo "no unwrap/expect in the reader modules"

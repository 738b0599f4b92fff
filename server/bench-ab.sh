#!/usr/bin/env bash
# Alternates `foresight bench plan` between builds of foresight, ROUNDS times each, and
# prints per row (budget / particles) the median over the runs of `%peak` and of `best %`.
# On a shared VM whose speed moves between runs, alternating builds in one sitting is
# what makes their figures comparable.
#
#   server/bench-ab.sh ROUNDS FORESIGHT_A FORESIGHT_B [...] [-- extra bench plan options]
set -euo pipefail
rounds=$1
shift
bins=()
while [ $# -gt 0 ] && [ "$1" != "--" ]; do
  bins+=("$1")
  shift
done
[ "${1:-}" = "--" ] && shift
out=$(mktemp)
trap 'rm -f "$out"' EXIT
for _ in $(seq "$rounds"); do
  for b in "${bins[@]}"; do
    MATMUL_NUM_THREADS=1 "$b" bench plan --min-seconds 1 "$@" 2>&1 |
      awk -v b="$b" '$1 ~ /^[0-9]+$/ && NF == 10 { print b, $1 "/" $2, $9, $10 }' >>"$out"
  done
done
python3 - "$out" <<'PY'
import collections, statistics, sys
rows = collections.defaultdict(list)
for line in open(sys.argv[1]):
    b, key, med, best = line.split()
    rows[(key, b)].append((float(med.rstrip('%')), float(best.rstrip('%'))))
order = sorted(rows, key=lambda k: (int(k[0].split('/')[1]), int(k[0].split('/')[0])))
print(f"{'budget/particles':>16}  {'%peak':>6}  {'best %':>6}  runs  build")
for key, b in order:
    v = rows[(key, b)]
    m = statistics.median(a for a, _ in v)
    bb = statistics.median(x for _, x in v)
    print(f"{key:>16}  {m:5.1f}%  {bb:5.1f}%  {len(v):>4}  {b}")
PY

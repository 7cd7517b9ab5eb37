#!/usr/bin/env bash
# Interleaved A/B runs of several bench_semapp binaries (e.g. copies built
# from two commits), so that each sees the same machine load:
#
#   bench/ab.sh WORK ROWS ROUNDS BINARY...
#
# WORK: a directory prepared by `bench_semapp --work WORK --prepare`;
# ROWS: comma-separated row ids; ROUNDS: how often to run each binary in
# turn. Prints every run's median, then per binary and row the median of
# those medians.
set -euo pipefail
if [ $# -lt 4 ]; then
    echo "usage: bench/ab.sh WORK ROWS ROUNDS BINARY..." >&2
    exit 2
fi
work=$1 rows=$2 rounds=$3
shift 3
out=$(mktemp)
trap 'rm -f "$out"' EXIT
for _ in $(seq "$rounds"); do
    for bin in "$@"; do
        "$bin" --work "$work" --rows "$rows" 2>/dev/null |
            BIN="$bin" python3 -c '
import json, os, sys
for line in sys.stdin:
    for row in json.loads(line).get("rows", []):
        print(os.environ["BIN"], row["id"], row["median"] * 1000)' | tee -a "$out"
    done
done
python3 - "$out" <<'PY'
import collections, statistics, sys
runs = collections.defaultdict(list)
for line in open(sys.argv[1]):
    binary, row, ms = line.split()
    runs[(row, binary)].append(float(ms))
print()
for (row, binary), ms in sorted(runs.items()):
    print(f"{row:28s} {binary:40s} median {statistics.median(ms):8.1f} ms  of {len(ms)}")
PY

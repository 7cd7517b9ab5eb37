#!/usr/bin/env bash
# semapp vs PyTorch, side by side: the one command of docs/performance.md.
#
#   bench/run.sh [--quick] [--rows id1,id2] [--rounds N]
#
# Creates bench/.venv (PyTorch, numpy, POT, pandas from PyPI; first run only),
# builds the release benchmark, writes the shared inputs into a temporary
# directory, checks numerical parity of the two implementations, then runs
# every row on both sides, alternating (semapp, PyTorch, next row ...) so that
# both see the same machine load, and prints the table. Results:
# bench/results/latest.{json,md}. --rounds N (default 1) repeats the
# alternating loop N times; the table then gives each side's median of its
# N medians and the median (and range) of the N per-round ratios, which a
# slow minute on a shared machine moves far less than one round's ratio.
# latest.* is overwritten by the next run: copy a run worth keeping into the
# folder of its machine and date, bench/results/YYYY-MM-DD-<machine>/ (e.g.
# 2026-12-17-epyc-avx2/), as YYYY-MM-DD-<label>.{json,md}, and add its line
# to that folder's README.md (machine, command, each file's time and goal-row
# ratios; a new machine or date gets a new folder with such a README).
#
# Environment: BENCH_THREADS (default 2) threads on both sides;
# OMP_WAIT_POLICY (default PASSIVE: PyTorch's OpenMP workers otherwise spin
# and lose 3-5x when another process shares the cores; set ACTIVE on an idle
# machine to compare with PyTorch's default).
set -euo pipefail
cd "$(dirname "$0")/.."

QUICK=""
ROUNDS=1
ALL_ROWS="train_semapp2_tiny,infer_semapp2_tiny,predict_map_semapp2_tiny,spatial_emd,ground_truth,train_semapp2_small,infer_semapp2_small,train_semapp_cnn31,infer_semapp_cnn31"
ROWS="$ALL_ROWS"
while [ $# -gt 0 ]; do
    case "$1" in
        --quick) QUICK="--quick" ;;
        --rows) ROWS="$2"; shift ;;
        --rounds) ROUNDS="$2"; shift ;;
        *) echo "usage: bench/run.sh [--quick] [--rows a,b] [--rounds N]" >&2; exit 2 ;;
    esac
    shift
done
for row in ${ROWS//,/ }; do
    if [[ ",$ALL_ROWS," != *",$row,"* ]]; then
        echo "bench/run.sh: unknown row '$row' (rows: $ALL_ROWS)" >&2
        exit 2
    fi
done
if ! [[ "$ROUNDS" =~ ^[1-9][0-9]*$ ]]; then
    echo "bench/run.sh: --rounds needs a positive integer, got '$ROUNDS'" >&2
    exit 2
fi

THREADS="${BENCH_THREADS:-2}"
export OMP_WAIT_POLICY="${OMP_WAIT_POLICY:-PASSIVE}"
export RAYON_NUM_THREADS="$THREADS" OMP_NUM_THREADS="$THREADS" MKL_NUM_THREADS="$THREADS"

VENV=bench/.venv
PY="$VENV/bin/python"
if [ ! -x "$PY" ]; then
    echo "== creating $VENV (PyTorch from PyPI: several GB, first run only)"
    python3 -m venv "$VENV"
fi
if ! "$PY" -c "import torch, numpy, ot, pandas, safetensors" 2>/dev/null; then
    "$VENV/bin/pip" install -q -r bench/pytorch/requirements.txt
fi

echo "== building the release benchmark"
cargo build --release -q -p semapp-bench --bin bench_semapp --bin fma_peak
BIN=target/release/bench_semapp
# The machine's multiply-add peak now (register-only FMA loops), before and
# after the rounds: the ceiling the GFLOP/s columns read against.
peak() { target/release/fma_peak --threads "$THREADS" || echo null; }

WORK="$(mktemp -d -t semapp-bench.XXXXXX)"
trap 'rm -rf "$WORK"' EXIT

echo "== preparing shared inputs in $WORK"
"$BIN" --work "$WORK" --threads "$THREADS" --prepare >/dev/null

echo "== parity (same weights, same input)"
(cd bench/pytorch && "../../$PY" parity.py "$WORK/parity" --json "$WORK/parity.json")

load() { cut -d' ' -f1-3 /proc/loadavg; }
flags="$(grep -m1 '^flags' /proc/cpuinfo | grep -o -w -E 'avx2|fma|avx512f' | sort -u | tr '\n' ' ' | sed 's/ $//')"
cat >"$WORK/meta.json" <<EOF
{"date": "$(date -u +%Y-%m-%dT%H:%MZ)",
 "cpu": "$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | sed 's/^ //')",
 "cores": $(nproc), "flags": "$flags", "omp_wait_policy": "$OMP_WAIT_POLICY",
 "load_before": "$(load)", "rounds": $ROUNDS,
 "fma_peak_before": $(peak),
 "command": "bench/run.sh $QUICK --rows $ROWS --rounds $ROUNDS"}
EOF

for round in $(seq "$ROUNDS"); do
    for row in ${ROWS//,/ }; do
        echo "== $row (round $round of $ROUNDS)"
        "$BIN" --work "$WORK" --threads "$THREADS" --rows "$row" $QUICK >"$WORK/semapp_r${round}_$row.json"
        (cd bench/pytorch && "../../$PY" bench_torch.py --work "$WORK" --threads "$THREADS" --rows "$row" $QUICK) >"$WORK/torch_r${round}_$row.json"
    done
done

"$PY" - "$WORK/meta.json" "$(load)" "$(peak)" <<'EOF'
import json, sys
m = json.load(open(sys.argv[1])); m["load_after"] = sys.argv[2]
m["fma_peak_after"] = json.loads(sys.argv[3])
json.dump(m, open(sys.argv[1], "w"))
EOF

echo
"$PY" bench/report.py "$WORK" bench/results

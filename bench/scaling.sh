#!/usr/bin/env bash
# How semapp's time and memory grow with the map: simulated cities of
# 500², 1000², 2000² and 5000² cells (0.4 m), predicted with semapp2 tiny in
# strips (`semapp predict --tiled`) and, up to 2000², in memory; then every
# metric of a report on synthetic maps of the same sizes (bench emd_scaling).
#
#   bench/scaling.sh [--run RUN] [--sides "500 1000 2000 5000"] [--work DIR]
#
# RUN: a trained run of 13-class maps (default: one epoch of semapp2 tiny,
# Poisson objective on the log-linear prior, trained here on simulated
# cities: the weights do not change the time). Prints Markdown tables; the
# work directory keeps the maps and predictions for a rerun.
set -euo pipefail
cd "$(dirname "$0")/.."

RUN=""
SIDES="500 1000 2000 5000"
WORK="${TMPDIR:-/tmp}/semapp-scaling"
while [ $# -gt 0 ]; do
    case "$1" in
        --run) RUN="$2"; shift ;;
        --sides) SIDES="$2"; shift ;;
        --work) WORK="$2"; shift ;;
        *) echo "usage: bench/scaling.sh [--run RUN] [--sides \"500 1000\"] [--work DIR]" >&2; exit 2 ;;
    esac
    shift
done

cargo build --release -q -p semapp -p semapp-bench --bin semapp --bin emd_scaling
B="$PWD/target/release/semapp"
mkdir -p "$WORK"
TIME=(/usr/bin/time -f "%e %M")

if [ -z "$RUN" ]; then
    RUN="$WORK/run"
    if [ ! -f "$RUN/best.bpk" ]; then
        rm -rf "$WORK/train-sim" "$WORK/train-data" "$RUN"
        "$B" sim --out "$WORK/train-sim" --scenes 4 --size 60 --duration 120 \
            --import "$WORK/train-data" > /dev/null
        "$B" train --data "$WORK/train-data" --model semapp2 --preset tiny \
            --objective poisson+log-linear --val 1 --epochs 1 --out "$RUN" > /dev/null
    fi
fi

echo "| cells | windows | how | seconds | peak RSS (MB) | max abs(tiled - in memory) |"
echo "| --- | --- | --- | --- | --- | --- |"
for side in $SIDES; do
    metres=$(python3 -c "print($side * 0.4)")
    data="$WORK/city-$side"
    if [ ! -f "$data/city-000/semantics.npy" ]; then
        rm -rf "$WORK/sim-$side" "$data"
        read -r s kb < <("${TIME[@]}" "$B" sim --out "$WORK/sim-$side" --scenes 1 --size "$metres" \
            --map-resolution 0.4 --rate 0 --import "$data" 2>&1 > /dev/null | tail -1)
        echo "| $side² | | sim + import | $s | $((kb / 1024)) | |"
    fi
    out="$WORK/pred-$side"
    rm -rf "$out-tiled" "$out-memory"
    log="$WORK/tiled-$side.log"
    read -r s kb < <("${TIME[@]}" "$B" predict --run "$RUN" --data "$data" --scene city-000 \
        --tiled --out "$out-tiled" 2>&1 > "$log" | tail -1)
    windows=$(grep -o '[0-9]* windows' "$log" | head -1 | cut -d' ' -f1)
    echo "| $side² | $windows | tiled | $s | $((kb / 1024)) | |"
    if [ "$side" -le 2000 ]; then
        read -r s kb < <("${TIME[@]}" "$B" predict --run "$RUN" --data "$data" --scene city-000 \
            --no-score --px-per-cell 1 --out "$out-memory" 2>&1 > /dev/null | tail -1)
        diff=$(python3 - "$out-tiled/city-000_occupancy.npy" "$out-memory/city-000_occupancy.npy" <<'EOF'
import struct, sys
def load(p):
    b = open(p, "rb").read()
    n = struct.unpack("<H", b[8:10])[0]
    return memoryview(b[10 + n:]).cast("f")
a, b = load(sys.argv[1]), load(sys.argv[2])
print(f"{max(abs(x - y) for x, y in zip(a, b)):.1e} (peak {max(b):.1e})")
EOF
)
        echo "| $side² | $windows | in memory | $s | $((kb / 1024)) | $diff |"
    fi
done
echo
target/release/emd_scaling 128 256 $SIDES

#!/usr/bin/env bash
# Ground truth from a long trajectory file on a city-sized map: a simulated
# 2 km city (5000 x 5000 cells of 0.4 m) and a CSV of random walkers
# (default 10 million rows), imported with `semapp import map --tracks`.
# Prints wall seconds and peak RSS of the import with and without the
# tracks, so the difference is what the ground truth costs.
#
#   bench/ground_truth.sh [--side 5000] [--rows 10000000] [--work DIR]
#
# SEMAPP=path/to/semapp times another build (default: this checkout's
# release binary, built first).
set -euo pipefail
cd "$(dirname "$0")/.."

SIDE=5000
ROWS=10000000
WORK="${TMPDIR:-/tmp}/semapp-ground-truth"
while [ $# -gt 0 ]; do
    case "$1" in
        --side) SIDE="$2"; shift ;;
        --rows) ROWS="$2"; shift ;;
        --work) WORK="$2"; shift ;;
        *) echo "usage: bench/ground_truth.sh [--side 5000] [--rows 10000000] [--work DIR]" >&2; exit 2 ;;
    esac
    shift
done

if [ -z "${SEMAPP:-}" ]; then
    cargo build --release -q -p semapp
    SEMAPP="$PWD/target/release/semapp"
fi
TIME=(/usr/bin/time -f "%e %M")
mkdir -p "$WORK"
metres=$(python3 -c "print($SIDE * 0.4)")
sim="$WORK/sim-$SIDE"
if [ ! -f "$sim/city-000/map.png" ]; then
    rm -rf "$sim"
    "$SEMAPP" sim --out "$sim" --scenes 1 --size "$metres" --map-resolution 0.4 --rate 0 > /dev/null
fi
tracks="$WORK/tracks-$ROWS.csv"
if [ ! -f "$tracks" ]; then
    # Walkers at 1.3 m/s sampled at 2.5 Hz, 2500 samples (1000 s) each,
    # turning smoothly, reflected at the map's edges; rows grouped by track.
    python3 - "$tracks" "$ROWS" "$metres" <<'EOF'
import math, random, sys
path, rows, size = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
rng = random.Random(0)
per = 2500
with open(path + ".tmp", "w") as f:
    f.write("track_id,t_s,x_m,y_m\n")
    written, tid = 0, 0
    while written < rows:
        x, y = rng.uniform(0, size), rng.uniform(0, size)
        h = rng.uniform(0, 2 * math.pi)
        t0 = rng.uniform(0, 3600)
        lines = []
        for k in range(min(per, rows - written)):
            lines.append(f"{tid},{t0 + 0.4 * k:.1f},{x:.2f},{y:.2f}\n")
            h += rng.gauss(0, 0.2)
            x += 0.52 * math.cos(h)
            y += 0.52 * math.sin(h)
            if not 0 <= x < size: x = min(max(x, 0), size - 0.01); h = math.pi - h
            if not 0 <= y < size: y = min(max(y, 0), size - 0.01); h = -h
        f.writelines(lines)
        written += len(lines)
        tid += 1
import os
os.replace(path + ".tmp", path)
EOF
fi
echo "| import of a ${SIDE}² map | seconds | peak RSS (MB) |"
echo "| --- | ---: | ---: |"
for with in no yes; do
    out="$WORK/data-$with"
    rm -rf "$out"
    args=(import map --map "$sim/city-000/map.png" --shades "$sim/city-000/map_shades.png"
        --metres-per-pixel 0.4 --name city --out "$out")
    label="map only"
    if [ "$with" = yes ]; then
        args+=(--tracks "$tracks")
        label="map + $ROWS track rows"
    fi
    read -r s kb < <("${TIME[@]}" "$SEMAPP" "${args[@]}" 2>&1 > /dev/null | tail -1)
    echo "| $label | $s | $((kb / 1024)) |"
done

#!/bin/bash
# The log-linear model with route-flow features, baselines only, under both
# protocols: the settings tried before choosing the defaults (class context
# at 1-16 m, the flow averaged over 1.6 m, L2 penalty 1).
#   docs/results/sdd13-context/routes/sweep.sh data/sdd13 sweep-out [semapp binary]
# Prints one line per setting: its name, then the log-linear model's mean
# KL leave-one-map-out and leave-one-scene-out.
set -euo pipefail
data=$1 out=$2 semapp=${3:-semapp}
four=0.4,0.8,1.6,3.2
run() {
  local name=$1; shift
  local kl=()
  for g in map scene; do
    "$semapp" eval crossval --data "$data" --models class-prior,log-linear --group-by $g \
      --out "$out/$name-$g" "$@" > "$out/$name-$g.log"
    kl+=("$(grep '^| log-linear ' "$out/$name-$g/report.md" | awk -F'|' '{print $4}' | awk '{print $1}')")
  done
  echo "$name ${kl[*]}"
}
mkdir -p "$out"
run no-routes
run routes-1.6 --loglinear-routes
run routes-1.6-l2-0.3 --loglinear-routes --loglinear-l2 0.3
run routes-4radii --loglinear-routes --loglinear-route-radii $four
run routes-4radii-l2-0.1 --loglinear-routes --loglinear-route-radii $four --loglinear-l2 0.1
run routes-4radii-l2-10 --loglinear-routes --loglinear-route-radii $four --loglinear-l2 10
run routes-4radii-context-2-8 --loglinear-routes --loglinear-route-radii $four --loglinear-radii 2,8
run routes-4radii-context-4-16 --loglinear-routes --loglinear-route-radii $four --loglinear-radii 4,16
run routes-4radii-no-context --loglinear-routes --loglinear-route-radii $four --loglinear-radii ,
run on-class-prior-routes-4radii --loglinear-on-class-prior --loglinear-routes --loglinear-route-radii $four
run on-class-prior-routes-4radii-l2-10 --loglinear-on-class-prior --loglinear-routes --loglinear-route-radii $four --loglinear-l2 10
run on-class-prior-routes-4radii-context-16 --loglinear-on-class-prior --loglinear-routes --loglinear-route-radii $four --loglinear-radii 16
run on-class-prior-routes-4radii-no-context --loglinear-on-class-prior --loglinear-routes --loglinear-route-radii $four --loglinear-radii ,
run on-class-prior-routes-4radii-no-context-l2-0.1 --loglinear-on-class-prior --loglinear-routes --loglinear-route-radii $four --loglinear-radii , --loglinear-l2 0.1
run on-class-prior-routes-4radii-no-context-l2-10 --loglinear-on-class-prior --loglinear-routes --loglinear-route-radii $four --loglinear-radii , --loglinear-l2 10
run on-class-prior-routes-4radii-no-context-l2-30 --loglinear-on-class-prior --loglinear-routes --loglinear-route-radii $four --loglinear-radii , --loglinear-l2 30
run on-class-prior-routes-1.6-no-context --loglinear-on-class-prior --loglinear-routes --loglinear-radii ,
run on-class-prior-routes-1.6-3.2-no-context --loglinear-on-class-prior --loglinear-routes --loglinear-route-radii 1.6,3.2 --loglinear-radii ,

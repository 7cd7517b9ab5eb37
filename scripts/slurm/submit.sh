#!/usr/bin/env bash
# Submits a cross-validation as a Slurm array (one task per fold) and the
# report job that merges it once every task has ended.
#
#   scripts/slurm/submit.sh DATA OUT [MODELS] [-- MORE CROSSVAL FLAGS]
#
# The number of folds is the number of DATA's scenes with occupancy ground
# truth (pass --folds in the flags to choose them; then set FOLDS=N here).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
DATA=${1:?usage: submit.sh DATA OUT [MODELS] [-- FLAGS]}
OUT=${2:?usage: submit.sh DATA OUT [MODELS] [-- FLAGS]}
if [ -z "${FOLDS:-}" ]; then
    FOLDS=$(find "$DATA" -mindepth 2 -maxdepth 2 -name occupancy.npy | wc -l)
fi
[ "$FOLDS" -ge 1 ] || { echo "no scene with ground truth in $DATA" >&2; exit 2; }
job=$(sbatch --parsable --array=0-$((FOLDS - 1)) "$here/crossval.sbatch" "$@")
echo "array job $job: $FOLDS folds into $OUT"
sbatch --parsable --dependency=afterany:"$job" --job-name=semapp-report \
    --output="semapp-report-%j.out" --wrap "${SEMAPP:-semapp} eval report '$OUT'"

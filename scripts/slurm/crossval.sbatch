#!/usr/bin/env bash
# One fold of `semapp eval crossval` per array task, all writing into one
# output directory; `semapp eval report OUT` merges them (submit.sh chains it).
#
#   sbatch --array=0-13 scripts/slurm/crossval.sbatch DATA OUT [MODELS] [-- MORE CROSSVAL FLAGS]
#
# --array: 0 .. (number of folds - 1); by default every map of DATA with
# ground truth is a fold, in name order (`semapp inspect DATA` lists them).
# Every task must get the same arguments: the first task records them in
# OUT/crossval.json and the others must match it. A killed task leaves its
# finished (fold, method) results; resubmitting its index resumes it.
#SBATCH --job-name=semapp-crossval
#SBATCH --cpus-per-task=2
#SBATCH --mem=8G
#SBATCH --time=02:00:00
#SBATCH --output=semapp-crossval-%A_%a.out
set -euo pipefail
DATA=${1:?usage: crossval.sbatch DATA OUT [MODELS] [-- FLAGS]}
OUT=${2:?usage: crossval.sbatch DATA OUT [MODELS] [-- FLAGS]}
MODELS=${3:-semapp2/poisson+log-linear,uniform,class-prior,log-linear}
shift $(( $# < 3 ? $# : 3 ))
[ "${1:-}" = "--" ] && shift
: "${SLURM_ARRAY_TASK_ID:?run as an array job (sbatch --array=...)}"
export RAYON_NUM_THREADS="${SLURM_CPUS_PER_TASK:-2}"
# --fold-index defaults to SLURM_ARRAY_TASK_ID.
exec "${SEMAPP:-semapp}" eval crossval --data "$DATA" --models "$MODELS" --out "$OUT" "$@"

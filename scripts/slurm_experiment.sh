#!/usr/bin/env bash
# One pfmarl experiment as a SLURM array: each array task runs one shard of the plan
# into the same folder on a shared file system; the last step aggregates.
#
#   pfmarl experiment --out runs/paper --dry-run [plan flags]   # writes runs/paper/plan.json
#   sbatch --array=1-8 scripts/slurm_experiment.sh runs/paper
#   # when every task has ended:
#   pfmarl aggregate runs/paper
#
# A task that dies (time limit, node failure) leaves no half-written cell: submit the
# same array again and only the unfinished cells run.
#SBATCH --job-name=pfmarl-experiment
#SBATCH --cpus-per-task=2
#SBATCH --time=04:00:00
set -euo pipefail
dir=${1:?usage: sbatch --array=1-N scripts/slurm_experiment.sh EXPERIMENT_DIR}
: "${SLURM_ARRAY_TASK_ID:?run this script through sbatch --array}"
count=${SLURM_ARRAY_TASK_COUNT:-${SLURM_ARRAY_TASK_MAX:?}}
pfmarl=${PFMARL:-pfmarl}
exec "$pfmarl" experiment --plan "$dir/plan.json" --out "$dir" \
    --shard "$SLURM_ARRAY_TASK_ID/$count" --threads "${SLURM_CPUS_PER_TASK:-2}"

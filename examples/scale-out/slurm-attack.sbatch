#!/usr/bin/env bash
# STRIVE scenarios at scale on Slurm: one array task per shard, then one merge job.
#
#   jobid=$(sbatch --parsable examples/scale-out/slurm-attack.sbatch)
#   sbatch --dependency=afterok:$jobid --wrap 'motionkit merge --from out/attack/shard-* --out out/attack/all'
#
# Every task attacks whole batches of the same seeded scene list (`--shard I/N`); a task that
# hits the time limit is requeued and continues where it stopped (`--resume`). Run locally
# without Slurm: SLURM_ARRAY_TASK_ID=0 SLURM_ARRAY_TASK_COUNT=1 bash slurm-attack.sbatch
#SBATCH --job-name=motionkit-attack
#SBATCH --array=0-7
#SBATCH --cpus-per-task=2
#SBATCH --mem=4G
#SBATCH --time=02:00:00
#SBATCH --requeue
#SBATCH --output=out/attack/slurm-%A_%a.log
set -euo pipefail
: "${SLURM_ARRAY_TASK_ID:?run under sbatch, or set SLURM_ARRAY_TASK_ID and SLURM_ARRAY_TASK_COUNT}"
: "${SLURM_ARRAY_TASK_COUNT:?}"
MOTIONKIT=${MOTIONKIT:-motionkit}
OUT=${OUT:-out/attack}
SCENES=${SCENES:-200}
PLANNER=${PLANNER:-rule}
EXTRA=${EXTRA:-}
i=$SLURM_ARRAY_TASK_ID
n=$SLURM_ARRAY_TASK_COUNT
dir="$OUT/shard-$i"
resume=()
[ -f "$dir/summary.json" ] && resume=(--resume)
# shellcheck disable=SC2086 # EXTRA holds extra options, split on purpose
"$MOTIONKIT" -q --threads "${SLURM_CPUS_PER_TASK:-2}" --seed 0 strive attack \
  --planner "$PLANNER" --scenes "$SCENES" --shard "$i/$n" --out "$dir" "${resume[@]}" $EXTRA

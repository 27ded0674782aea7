#!/usr/bin/env bash
# One stage of the benchmark as a Slurm job array: array task i of N runs `--shard i/N` of it.
#
#   sbatch --array=0-7 docs/slurm-array.sh generate --config default --out data/default
#   sbatch --array=0-7 --dependency=afterok:JOB docs/slurm-array.sh predict-map \
#       --checkpoint checkpoints/default/map.pt --data data/default --split test --out maps/pred-test.jsonl
#   sbatch --array=0-7 docs/slurm-array.sh closed-loop --config default --map-source gt --episodes 200 \
#       --out runs/closed-loop-gt
#
# Shard i takes items i, i + N, ... of the stage's fixed work list (vmn/shards.py), with the
# same per-item seeds as one process, so the N tasks together write what one command writes.
# They must share the output folder. Merging: `generate`'s last shard to finish writes the
# manifest, `closed-loop`'s writes the merged episodes.jsonl and metrics.json (or rerun the
# command without --shard: it merges, and redoes whatever a failed task left undone);
# `predict-map` writes OUT with .shard-i-of-N before its extension, and the N files go
# together to `vmnbench evaluate --pred` or `vmnbench run --pred-maps`.
#
# VMNBENCH: the program (default: vmnbench on PATH, e.g. the venv's .venv/bin/vmnbench).
# Outside Slurm (a test, a rehearsal) set SLURM_ARRAY_TASK_ID and SLURM_ARRAY_TASK_COUNT yourself.
#
#SBATCH --job-name=vmnbench
#SBATCH --cpus-per-task=2
#SBATCH --time=04:00:00
#SBATCH --output=slurm-%A_%a.out
set -euo pipefail

stage=${1:?usage: sbatch --array=0-N docs/slurm-array.sh generate/predict-map/closed-loop ARGS...}
shift
case "$stage" in
  generate | predict-map | closed-loop) ;;
  *) echo "slurm-array.sh: $stage has no --shard (expected generate, predict-map or closed-loop)" >&2; exit 2 ;;
esac
: "${SLURM_ARRAY_TASK_ID:?not a job array task: submit with sbatch --array=0-N}"
count=${SLURM_ARRAY_TASK_COUNT:?not a job array task: submit with sbatch --array=0-N}
index=$((SLURM_ARRAY_TASK_ID - ${SLURM_ARRAY_TASK_MIN:-0}))   # --array=1-8 works too

# Each task computes on the cores Slurm gave it, one process of one torch thread a core (a
# --workers among ARGS comes later, so it wins).
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
args=(--workers "${SLURM_CPUS_PER_TASK:-1}")
while [ "$#" -gt 0 ]; do
  if [ "$stage" = predict-map ] && [ "$1" = --out ] && [ "$#" -ge 2 ]; then
    out=$2
    case "$out" in
      *.jsonl) args+=(--out "${out%.jsonl}.shard-$index-of-$count.jsonl") ;;
      *) args+=(--out "$out.shard-$index-of-$count") ;;
    esac
    shift 2
  else
    args+=("$1")
    shift
  fi
done

# shellcheck disable=SC2086  # VMNBENCH may be a command with arguments (python -m eval.cli)
exec ${VMNBENCH:-vmnbench} "$stage" "${args[@]}" --shard "$index/$count"

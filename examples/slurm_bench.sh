#!/usr/bin/env bash
# `rpg bench` as a SLURM job array: N shards of the dataset's objects, then one merge job.
#
#   examples/slurm_bench.sh DATASET OUT [N] [extra rpg bench flags...]
#
# Run it on the login node: it submits itself as an array of N tasks (task i runs
# `rpg bench DATASET -o OUT/shard-i --shard i/N`), then a merge job that starts only when every
# shard succeeded (`--dependency=afterok`) and writes OUT/merged/{table.md,rows.csv,rows.jsonl,grid.png},
# the same table as one unsharded run. Shards share one stage cache (OUT/work/<object>/, one folder per
# object, so shards never touch the same folder). A rerun of the same command resumes: finished rows
# are skipped. Example (the paper's ablation, 4 views, trained rpg-tiny weights by default):
#
#   examples/slurm_bench.sh ../shared/data/real runs/ablation 8 --init random,inv,pad,interp
#
# The directives below are the defaults of each array task; the submission overrides --array with 0-(N-1).
#SBATCH --job-name=rpg-bench
#SBATCH --array=0-7
#SBATCH --gres=gpu:1
#SBATCH --cpus-per-task=8
#SBATCH --mem=32G
#SBATCH --time=04:00:00
#SBATCH --output=rpg-bench-%A_%a.log

set -euo pipefail

DATASET=${1:?usage: slurm_bench.sh DATASET OUT [N] [rpg bench flags...]}
OUT=${2:?usage: slurm_bench.sh DATASET OUT [N] [rpg bench flags...]}
N=${3:-8}
shift $(( $# < 3 ? $# : 3 ))

if [[ -z "${SLURM_ARRAY_TASK_ID:-}" ]]; then
    # login node: submit the array (this script) and the merge job that waits for all of it
    mkdir -p "$OUT"
    ARRAY_ID=$(sbatch --parsable --array=0-$((N - 1)) "$0" "$DATASET" "$OUT" "$N" "$@")
    SHARDS=()
    for ((i = 0; i < N; i++)); do SHARDS+=("$OUT/shard-$i"); done
    MERGE_ID=$(sbatch --parsable --job-name=rpg-bench-merge --dependency=afterok:"$ARRAY_ID" \
        --ntasks=1 --cpus-per-task=2 --time=00:30:00 --output="$OUT/merge-%j.log" \
        --wrap "rpg bench --merge ${SHARDS[*]} -o $OUT/merged --json > $OUT/merged.json")
    echo "submitted array $ARRAY_ID ($N shards) and merge job $MERGE_ID; results in $OUT/merged/"
    exit 0
fi

# array task: one shard
rpg bench "$DATASET" -o "$OUT/shard-$SLURM_ARRAY_TASK_ID" --work-root "$OUT/work" \
    --shard "$SLURM_ARRAY_TASK_ID/$N" --device cuda "$@"

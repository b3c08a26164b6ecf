#!/usr/bin/env bash
# GeoTransformer's scene-level A/B at `--size cpu` on the cluttered built-in scenes: the trainings (one
# process per seed, one thread each), then evaluation-only passes that reuse them (`--load-dir`): the
# pooled 3DMatch-like table, the low-overlap test split and RANSAC, and the KITTI-like streets.
#
# usage: bash benchmarks/geotransformer/cpu_cluttered.sh [RUNS_DIR]     (default runs/geotr-cpu-cluttered)
#   SEEDS="0 1 2"   the training seeds (default "0 1"; each takes about 80 min on one thread of a 2-core CPU)
#   PARALLEL=2      seeds trained at once (one thread each)
#   RANSAC_ITERATIONS=5000   RANSAC's most hypotheses (the paper's 50,000 is about 10x slower on a CPU)
#   KITTI_SIZE=quick  the size of the street runs (at cpu a training step takes seconds: hours per arm)
#   KITTI_SEEDS="0 1 2"
set -euo pipefail

runs=${1:-runs/geotr-cpu-cluttered}
seeds=${SEEDS:-"0 1"}
parallel=${PARALLEL:-2}
iterations=${RANSAC_ITERATIONS:-5000}
kitti_size=${KITTI_SIZE:-quick}
common=(--adapter geotransformer --size cpu --threads 1 --no-progress)
mkdir -p "$runs"

train_seeds() {  # $1: a subfolder of $runs; the rest: extra options
    local where=$1; shift
    local s
    for s in $seeds; do
        imatcher compare "${common[@]}" "$@" --seeds "$s" --out "$runs/$where/seed-$s" \
            > "$runs/$where-seed-$s.log" 2>&1 &
        while (( $(jobs -rp | wc -l) >= parallel )); do wait -n; done
    done
    wait
}

# shellcheck disable=SC2086
pool() {  # $1: the trainings' folder, $2: the pooled table's folder; the rest: extra options
    local from=$1 to=$2; shift 2
    imatcher compare "${common[@]}" "$@" --seeds $seeds --load-dir "$runs/$from" --out "$runs/$to"
}

train_seeds 3dmatch
pool 3dmatch 3dmatch-pooled
pool 3dmatch 3dlomatch-pooled --scene-test-subset 3DLoMatch
pool 3dmatch 3dmatch-ransac-pooled --scene-estimator ransac --ransac-iterations "$iterations"
seeds=${KITTI_SEEDS:-"0 1 2"}
common=(--adapter geotransformer --preset kitti --size "$kitti_size" --threads 1 --no-progress)
train_seeds kitti
pool kitti kitti-pooled
pool kitti kitti-ransac-pooled --scene-estimator ransac --ransac-iterations "$iterations"
echo "tables: $runs/*-pooled/table.md"

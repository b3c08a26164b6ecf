#!/usr/bin/env bash
# GeoTransformer's scene-level A/B at `--size cpu`, as the current tables were made: per seed, the two arms
# trained at once (two `imatcher train` processes, one thread each), then evaluation-only passes that reuse
# the trainings (`compare --load-dir`, one process per seed and setting), then the seeds pooled without
# evaluating again (`benchmarks/pool_compares.py`).
#
# usage: bash benchmarks/geotransformer/cpu_scenes.sh [RUNS_DIR]     (default runs/geotr-cpu)
#   SEEDS="0 1 2"       the seeds (each training takes about 50 min per arm, the arms side by side on 2 cores)
#   STEPS="train evaluate pool"   the phases to run (evaluate and pool reuse what an earlier call left)
#   SETTINGS="3dmatch 3dlomatch ransac"   3DMatch-like test split (the paper's protocol, LGR), the low-overlap
#                       split (3DLoMatch-like, LGR), the 3DMatch-like split under RANSAC
#   PARALLEL=2          evaluations at once (one thread each)
#   RANSAC_ITERATIONS=5000   RANSAC's most hypotheses (the paper's 50,000 is about 10x slower on a CPU)
# Writes RUNS_DIR/seed-S/train/{sinkhorn,imatcher}, RUNS_DIR/SETTING-S (one compare each) and RUNS_DIR/SETTING.md;
# the thresholds chosen on validation by the 3dmatch pass (copied to RUNS_DIR/seed-S/results.json) serve the others.
set -euo pipefail

runs=${1:-runs/geotr-cpu}
seeds=${SEEDS:-"0 1 2"}
steps=${STEPS:-"train evaluate pool"}
settings=${SETTINGS:-"3dmatch 3dlomatch ransac"}
parallel=${PARALLEL:-2}
iterations=${RANSAC_ITERATIONS:-5000}
common=(--adapter geotransformer --size cpu --threads 1 --no-progress)
export OMP_NUM_THREADS=1
mkdir -p "$runs"

setting_options() {  # $1: a setting's name -> its compare options
    case $1 in
        3dmatch) ;;
        3dlomatch) echo --scene-test-subset 3DLoMatch ;;
        ransac) echo --scene-estimator ransac --ransac-iterations "$iterations" ;;
        *) echo "unknown setting $1" >&2; return 1 ;;
    esac
}

throttle() { while (( $(jobs -rp | wc -l) >= parallel )); do wait -n; done; }

if [[ " $steps " == *" train "* ]]; then
    for s in $seeds; do
        for arm in sinkhorn imatcher; do
            imatcher train "${common[@]}" --matcher "$arm" --seed "$s" --out "$runs/seed-$s/train/$arm" \
                > "$runs/train-$s-$arm.log" 2>&1 &
        done
        wait
    done
fi

if [[ " $steps " == *" evaluate "* ]]; then
    for setting in $settings; do
        read -r -a extra <<< "$(setting_options "$setting")"
        for s in $seeds; do
            [[ -f "$runs/$setting-$s/results.json" ]] && continue
            imatcher compare "${common[@]}" "${extra[@]}" --seeds "$s" --load-dir "$runs/seed-$s" \
                --out "$runs/$setting-$s" > "$runs/$setting-$s.log" 2>&1 &
            throttle
        done
        if [[ $setting == 3dmatch ]]; then  # the other settings reuse its validation choices (results.json)
            wait
            for s in $seeds; do cp "$runs/3dmatch-$s/results.json" "$runs/seed-$s/results.json"; done
        fi
    done
    wait
fi

if [[ " $steps " == *" pool "* ]]; then
    here=$(dirname "$0")
    for setting in $settings; do
        folders=()
        for s in $seeds; do folders+=("$runs/$setting-$s"); done
        python "$here/../pool_compares.py" "${folders[@]}" > "$runs/$setting.md"
        echo "$runs/$setting.md"
    done
fi

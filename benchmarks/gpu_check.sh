#!/usr/bin/env bash
# The GPU check: CUDA tests, the GPU-readiness probes (host syncs of a forward+backward, a CUDA-graph
# capture of the eval forward, torch.compile against eager, the dense stage's training memory),
# `imatcher bench`, the dense-stage benchmark and `compare --quick` on one GPU, in under 8 minutes,
# with every table, log and the environment in one folder.
#
# Runs the project from the working tree (PYTHONPATH, nothing installed) with the PyTorch already on
# the machine (never pip-installs torch); learning3d 0.1.0 comes as a wheel from benchmarks/wheels/
# (benchmarks/fetch_wheels.sh, run beforehand on a machine with network), installed offline into a
# scratch folder. Each step has a time budget (`timeout`); a failed step does not stop the others;
# summary.md lists each step's status and time.
#
# Outputs ($OUT if set, else runs/gpu_check-<time>/; at most 8 files, the device tool's limit):
#   summary.md       steps (status, seconds, budget), test counts and every table
#   environment.txt  nvidia-smi, python, torch, CUDA, cuDNN, the GPU, package versions, git commit
#   tests.log readiness.log bench.log dense.log compare.log   the steps' full output (readiness: syncs,
#                    CUDA graph, compiled bench, dense-stage memory; compare: both adapters)
#   artifacts.tar.gz compare folders (table.md, results.json, plots/, train logs; no weights),
#                    bench-B<b>.jsonl, bench-B<b>.png, junit.xml
set -uo pipefail

usage() {
    cat <<'EOF'
usage: bash benchmarks/gpu_check.sh [--dry-run] [--device DEV] [--out DIR] [--budget SECONDS]

  --dry-run         the same steps on the CPU at reduced sizes (to know the script works without a GPU)
  --device DEV      torch device of the check (default cuda; --device cpu implies --dry-run sizes)
  --out DIR         output folder (default: $OUT if set, else runs/gpu_check-<time>/)
  --budget SECONDS  wall-clock budget of the whole check (default 470 on a GPU, 2700 for a dry run)
  -h, --help        this text

Environment: PYTHON (default python3), IMATCHER_WHEELS (default benchmarks/wheels).
EOF
}

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
DEVICE=cuda
DRY=0
OUTDIR="${OUT:-}"
BUDGET=""
while [[ $# -gt 0 ]]; do
    case "$1" in
        --dry-run) DRY=1; DEVICE=cpu ;;
        --device) DEVICE="${2:?--device needs a value}"; shift ;;
        --out) OUTDIR="${2:?--out needs a value}"; shift ;;
        --budget) BUDGET="${2:?--budget needs a value}"; shift ;;
        -h|--help) usage; exit 0 ;;
        *) echo "gpu_check.sh: unknown argument: $1" >&2; usage >&2; exit 2 ;;
    esac
    shift
done
[[ "$DEVICE" == cpu ]] && DRY=1
[[ -z "$BUDGET" ]] && { if [[ $DRY == 1 ]]; then BUDGET=2700; else BUDGET=470; fi; }
[[ -z "$OUTDIR" ]] && OUTDIR="$ROOT/runs/gpu_check-$(date +%Y%m%d-%H%M%S)"
mkdir -p "$OUTDIR" || exit 1
OUTDIR="$(cd "$OUTDIR" && pwd)"
PY="${PYTHON:-python3}"
WHEELS="${IMATCHER_WHEELS:-$ROOT/benchmarks/wheels}"
WORK="$(mktemp -d "${TMPDIR:-/tmp}/gpu_check.XXXXXX")"
trap 'rm -rf "$WORK"' EXIT
START=$(date +%s)
DEADLINE=$((START + BUDGET))
RESERVE=15  # seconds kept for the summary and the archive

cd "$ROOT" || exit 1
export PYTHONUNBUFFERED=1 MPLBACKEND=Agg PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_INDEX=1
export PYTHONPATH="$ROOT:$ROOT/adapters/dcp:$ROOT/adapters/rpmnet:$ROOT/adapters/geotransformer:$ROOT/adapters/logdesc${PYTHONPATH:+:$PYTHONPATH}"

NOTES=()
# learning3d (and any other wheel carried): offline, into the scratch folder, first on the path.
shopt -s nullglob
wheels=("$WHEELS"/*.whl)
if [[ ${#wheels[@]} -gt 0 ]]; then
    if "$PY" -m pip install -q --no-deps --no-index --no-compile --no-cache-dir --target "$WORK/site" "${wheels[@]}" \
            >"$WORK/pip.log" 2>&1; then
        export PYTHONPATH="$WORK/site:$PYTHONPATH"
        NOTES+=("wheels installed offline from ${WHEELS#"$ROOT"/}: $(cd "$WHEELS" && echo *.whl)")
    else
        NOTES+=("wheel install FAILED: $(tail -n 3 "$WORK/pip.log" | tr '\n' ' ')")
    fi
elif ! "$PY" -c "import learning3d" 2>/dev/null; then
    NOTES+=("no wheel in ${WHEELS#"$ROOT"/} and learning3d is not installed: run benchmarks/fetch_wheels.sh first")
fi
missing=$("$PY" - <<'EOF'
import importlib.util
names = ["torch", "numpy", "scipy", "h5py", "tqdm", "matplotlib", "PIL", "sklearn", "learning3d", "pytest", "hypothesis"]
print(" ".join(n for n in names if importlib.util.find_spec(n) is None))
EOF
)
[[ -n "$missing" ]] && NOTES+=("missing Python packages: $missing")

# --------------------------------------------------------------------------------------- steps
STEP_NAMES=(); STEP_STATUS=(); STEP_SECONDS=(); STEP_BUDGETS=(); STEP_LOGS=()

record() {  # name status seconds budget
    STEP_NAMES+=("$1"); STEP_STATUS+=("$2"); STEP_SECONDS+=("$3"); STEP_BUDGETS+=("$4")
    local budget="${4}s"; [[ $4 == - ]] && budget="none"
    printf '[gpu_check] %-15s %-22s %4ss (budget %s)\n' "$1" "$2" "$3" "$budget"
}

# step NAME BUDGET LOG CMD...: run CMD under `timeout` within both its budget and the global deadline,
# its output appended to LOG.
step() {
    local name=$1 budget=$2 log=$3; shift 3
    STEP_LOGS+=("$(basename "$log")")
    local left=$((DEADLINE - RESERVE - $(date +%s)))
    (( left < budget )) && budget=$left
    if (( budget < 20 )); then
        record "$name" "skipped (no time left)" 0 "$budget"; return
    fi
    local t0 rc status
    t0=$(date +%s)
    echo "\$ $*" >>"$log"
    timeout -k 10 "$budget" "$@" >>"$log" 2>&1
    rc=$?
    case $rc in
        0) status=ok ;;
        124|137) status="TIMEOUT" ;;
        *) status="FAILED (exit $rc)" ;;
    esac
    record "$name" "$status" $(($(date +%s) - t0)) "$budget"
}

environment() {
    echo "date: $(date -u +%Y-%m-%dT%H:%M:%SZ)"
    echo "host: $(uname -n) ($(getconf _NPROCESSORS_ONLN) CPUs)"
    echo "git: $(git -C "$ROOT" rev-parse HEAD 2>/dev/null) $(git -C "$ROOT" status --porcelain 2>/dev/null | grep -q . && echo '(with uncommitted changes)')"
    echo "mode: device=$DEVICE dry_run=$DRY budget=${BUDGET}s"
    for n in "${NOTES[@]}"; do echo "note: $n"; done
    echo
    timeout 90 "$PY" - "$DEVICE" <<'EOF'
import importlib.metadata as md
import platform
import sys

import torch

print(f"python: {sys.version.split()[0]} ({sys.executable})")
print(f"torch: {torch.__version__}, CUDA (build): {torch.version.cuda}, cuDNN: {torch.backends.cudnn.version()}")
print(f"threads: {torch.get_num_threads()}, machine: {platform.machine()}")
print(f"cuda available: {torch.cuda.is_available()}")
if torch.cuda.is_available():
    for i in range(torch.cuda.device_count()):
        p = torch.cuda.get_device_properties(i)
        print(f"gpu {i}: {p.name}, {p.total_memory / 2**30:.1f} GiB, {p.multi_processor_count} SMs, "
              f"capability {p.major}.{p.minor}")
want = sys.argv[1]
torch.empty(1, device=want)  # fails here, in the environment step, if the device is unusable
print(f"device under test: {want}")
for name in ("numpy", "scipy", "h5py", "tqdm", "matplotlib", "pillow", "scikit-learn", "learning3d", "pytest",
             "hypothesis"):
    try:
        print(f"{name}: {md.version(name)}")
    except md.PackageNotFoundError:
        print(f"{name}: MISSING")
import learning3d  # noqa: E402

print(f"learning3d from: {learning3d.__file__}")
import imatcher_core  # noqa: E402

print(f"imatcher_core from: {imatcher_core.__file__}")
EOF
    echo
    if command -v nvidia-smi >/dev/null; then nvidia-smi; else echo "nvidia-smi: not found"; fi
}

# The bench runs once per batch size (its table is printed at the end of a run: a B=8 run that runs out
# of time leaves the B=1 table).
if [[ $DRY == 1 ]]; then  # a shared CPU: one thread per process, tiny sizes, a small synthetic set
    export OMP_NUM_THREADS=1
    BATCHES=(1 2)
    BENCH_ARGS=(--sizes 32,64 --dims 16 --iters 100 --repeats 1)
    DENSE_ARGS=(--patches 2 --points 64 128 --channels 16 --repeats 1 --warmup 0)
    COMPARE_ARGS=(--epochs 1 --synthetic-frames 6 2 --max-train-pairs 8 --max-test-pairs 2 --threads 1)
    SYNC_ARGS=(--points 48 --dim 32 --k 6)
    COMPILE_ARGS=(--sizes 48 --dims 32 --batches 2 --k 6 --repeats 1 --modes forward)
    MEMORY_ARGS=(--config 4,64,12 --config 2,128,32 --channels 32)
    B_TESTS=900; B_BENCH=(240 240); B_DENSE=240; B_DCP=400; B_RPM=400; B_SYNC=120; B_COMPILE=300; B_MEMORY=240
else
    BATCHES=(1 8)
    BENCH_ARGS=(--sizes 256,768,2048 --dims 96,256 --iters 100 --repeats 5)
    DENSE_ARGS=(--patches 256 --points 64 128 --channels 256 --repeats 5 --warmup 2)
    COMPARE_ARGS=()
    SYNC_ARGS=()
    COMPILE_ARGS=(--sizes 256 --dims 256 --batches 1 --repeats 10)
    MEMORY_ARGS=()
    B_TESTS=100; B_BENCH=(40 70); B_DENSE=30; B_DCP=100; B_RPM=100; B_SYNC=40; B_COMPILE=110; B_MEMORY=40
fi

t0=$(date +%s)
if environment >"$OUTDIR/environment.txt" 2>&1; then env_status=ok; else env_status="FAILED"; fi
STEP_LOGS+=(environment.txt)
record environment "$env_status" $(($(date +%s) - t0)) -

step tests "$B_TESTS" "$OUTDIR/tests.log" env IMATCHER_TEST_DEVICE="$DEVICE" "$PY" -m pytest -q -m cuda \
    -p no:cacheprovider --continue-on-collection-errors --junitxml="$WORK/junit.xml" -o junit_family=xunit1
# GPU readiness: syncs (target 0) + CUDA graph, compiled vs eager, dense-stage training memory.
step sync_graphs "$B_SYNC" "$OUTDIR/readiness.log" "$PY" benchmarks/gpu_readiness/sync_and_graphs.py \
    --device "$DEVICE" "${SYNC_ARGS[@]}"
step bench_compile "$B_COMPILE" "$OUTDIR/readiness.log" "$PY" -m imatcher_core.experiments.cli bench --compile \
    --device "$DEVICE" "${COMPILE_ARGS[@]}"
step dense_memory "$B_MEMORY" "$OUTDIR/readiness.log" "$PY" benchmarks/gpu_readiness/dense_memory.py \
    --device "$DEVICE" "${MEMORY_ARGS[@]}"
for i in "${!BATCHES[@]}"; do
    b=${BATCHES[$i]}
    step "bench_B$b" "${B_BENCH[$i]}" "$OUTDIR/bench.log" "$PY" -m imatcher_core.experiments.cli bench \
        --device "$DEVICE" --batches "$b" "${BENCH_ARGS[@]}" --jsonl "$WORK/bench-B$b.jsonl" --plot "$WORK/bench-B$b.png"
done
step dense "$B_DENSE" "$OUTDIR/dense.log" "$PY" benchmarks/bench_dense_matching.py --device "$DEVICE" "${DENSE_ARGS[@]}"
for adapter in dcp rpmnet; do
    budget=$B_DCP; [[ $adapter == rpmnet ]] && budget=$B_RPM
    step "compare_$adapter" "$budget" "$OUTDIR/compare.log" "$PY" -m imatcher_core.experiments.cli compare \
        --adapter "$adapter" --quick --device "$DEVICE" --out "$WORK/compare-$adapter" --cache-dir "$WORK/cache" \
        --no-progress "${COMPARE_ARGS[@]}"
done

# -------------------------------------------------------------------------------------- summary
tables_of() { grep -E '^\|' "$1" 2>/dev/null; }  # the markdown table lines of a log
TOTAL=$(($(date +%s) - START))
{
    echo "# GPU check ($( [[ $DRY == 1 ]] && echo "DRY RUN on the CPU, reduced sizes" || echo "device $DEVICE"))"
    echo
    echo "$(grep -E '^(gpu 0|torch|git|date):' "$OUTDIR/environment.txt" | sed 's/^/- /')"
    echo "- total wall time: ${TOTAL} s (budget ${BUDGET} s)"
    for n in "${NOTES[@]}"; do echo "- note: $n"; done
    echo
    echo "| step | status | seconds | budget (s) | log |"
    echo "|---|---|---:|---:|---|"
    for i in "${!STEP_NAMES[@]}"; do
        echo "| ${STEP_NAMES[$i]} | ${STEP_STATUS[$i]} | ${STEP_SECONDS[$i]} | ${STEP_BUDGETS[$i]} | ${STEP_LOGS[$i]} |"
    done
    echo
    echo "## Tests (\`pytest -m cuda\`, IMATCHER_TEST_DEVICE=$DEVICE)"
    echo
    echo '```'
    grep -E '^(FAILED|ERROR)|passed|failed|error|no tests ran' "$OUTDIR/tests.log" 2>/dev/null | grep -v '^\$ ' | tail -n 40
    echo '```'
    echo
    echo "## GPU readiness (benchmarks/gpu_readiness: syncs, CUDA graph, compiled vs eager, dense-stage memory)"
    echo
    grep -E '^(device|dense stage|On the CPU|CUDA graph:)' "$OUTDIR/readiness.log" 2>/dev/null
    echo
    tables_of "$OUTDIR/readiness.log"
    echo
    echo "## imatcher bench ($DEVICE)"
    echo
    grep -E '^device:' "$OUTDIR/bench.log" 2>/dev/null | head -n 1
    echo
    tables_of "$OUTDIR/bench.log" | awk 'NR == 1 || NR == 2 || !/^\| B \|/ && !/^\|---/'
    echo
    echo "## Dense stage (benchmarks/bench_dense_matching.py)"
    echo
    echo '```'
    sed -n '/^float32 matmul precision/,$p' "$OUTDIR/dense.log" 2>/dev/null
    echo '```'
    for adapter in dcp rpmnet; do
        echo
        echo "## compare --adapter $adapter --quick (ms/pair: per-pair evaluation time on $DEVICE)"
        echo
        if [[ -f "$WORK/compare-$adapter/table.md" ]]; then
            cat "$WORK/compare-$adapter/table.md"
        else
            echo "(no table: see compare.log)"
            tail -n 5 "$OUTDIR/compare.log" 2>/dev/null
        fi
        grep -E "^outputs:.*compare-$adapter" "$OUTDIR/compare.log" 2>/dev/null
    done
} >"$OUTDIR/summary.md"

# Everything else in one archive (the device tool brings back 8 files at most); weights left out.
(cd "$WORK" && tar --exclude='*.pt' --exclude='cache' --exclude='site' -czf "$OUTDIR/artifacts.tar.gz" \
    $(ls -d compare-* bench-*.jsonl bench-*.png junit.xml 2>/dev/null)) || echo "[gpu_check] archive failed" >&2

echo "[gpu_check] done in ${TOTAL} s: $OUTDIR"
cat "$OUTDIR/summary.md" | head -n 20
failed=0
for s in "${STEP_STATUS[@]}"; do [[ $s == ok ]] || failed=1; done
exit $failed

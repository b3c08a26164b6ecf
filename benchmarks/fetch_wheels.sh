#!/usr/bin/env bash
# Download the wheels the GPU check (benchmarks/gpu_check.sh) installs offline: learning3d 0.1.0, pure
# Python (its pinned dependencies are not wanted: the GPU machine's torch, scipy, h5py, scikit-learn
# and tqdm serve). Run on a machine with network; benchmarks/wheels/ is git-ignored and carried to
# the GPU machine with the run.
set -euo pipefail
dest="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)/wheels"
python3 -m pip download -q --no-deps --only-binary=:all: learning3d==0.1.0 -d "$dest"
ls -l "$dest"

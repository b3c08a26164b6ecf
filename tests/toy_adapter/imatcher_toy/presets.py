"""The toy's presets (paper-table-like rows) and size presets."""

from __future__ import annotations

from typing import Any

from imatcher_core.matcher import IMatcherConfig
from imatcher_core.plugin import AdapterPreset

MATCHERS = ("sinkhorn", "imatcher")
#: The evaluation pose per matcher: the baseline's soft solve for its Sinkhorn, mutual top-1 for the iMatcher.
DEFAULT_ESTIMATORS = {"sinkhorn": "native", "imatcher": "mutual_top1"}
ESTIMATOR_LABELS = {"mutual_top1": "mutual top-1 + weighted Procrustes", "native": "the toy's soft solve"}

PRESETS: dict[str, AdapterPreset] = {
    "toy": AdapterPreset(name="toy", matcher=IMatcherConfig(feature_dim=16, k=4), epochs=2, batch_size=4, lr=1e-3,
                         emb_dims=16, data="synthetic-tudl"),
}

#: ``--size quick``: the smallest synthetic TUD-L set, seconds on a CPU.
SIZES: dict[str, dict[str, dict[str, Any]]] = {
    "quick": {
        "train": {"epochs": 2, "batch_size": 4},
        "data": {"num_src": 32, "num_tgt": 48, "synth_train_frames": 2, "synth_test_frames": 1,
                 "synth_image_size": (160, 120), "max_rotation_deg": 30.0},
    },
}

"""The mini model's paper presets take upstream's experiment configs where they have a value.

The fine matching's top-k and acceptance radius decide which correspondences the local-to-global registration
keeps and accepts, so a preset that differs from upstream's changes both arms' poses. Hand-copied values below;
with ``IMATCHER_GEOTRANSFORMER_SRC`` naming a checkout they are read from its ``experiments/*/config.py``.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
from imatcher_geotransformer.training import MODEL_CONFIGS, SIZES

from imatcher_core.experiments.train.command import size_for_preset

#: upstream's values: experiments/geotransformer.{3dmatch.stage4,kitti.stage5}.gse.k3.max.oacl.stage2.sinkhorn
UPSTREAM = {
    "3dmatch": {"backbone.num_stages": 4, "backbone.init_voxel_size": 0.025, "geotransformer.hidden_dim": 256,
                "geotransformer.output_dim": 256, "geotransformer.sigma_d": 0.2, "fine_matching.topk": 3,
                "fine_matching.acceptance_radius": 0.1, "model.num_points_in_patch": 64,
                "model.ground_truth_matching_radius": 0.05, "coarse_matching.num_correspondences": 256,
                "coarse_matching.num_targets": 128},
    "kitti": {"backbone.num_stages": 5, "backbone.init_voxel_size": 0.3, "geotransformer.hidden_dim": 128,
              "geotransformer.output_dim": 256, "geotransformer.sigma_d": 4.8, "fine_matching.topk": 2,
              "fine_matching.acceptance_radius": 0.6, "model.num_points_in_patch": 128,
              "model.ground_truth_matching_radius": 0.6, "coarse_matching.num_correspondences": 256,
              "coarse_matching.num_targets": 128},
}
OURS = {"backbone.num_stages": "num_stages", "backbone.init_voxel_size": "voxel_size",
        "geotransformer.hidden_dim": "hidden_dim", "geotransformer.output_dim": "output_dim",
        "geotransformer.sigma_d": "sigma_d", "fine_matching.topk": "topk",
        "fine_matching.acceptance_radius": "acceptance_radius", "model.num_points_in_patch": "num_points_in_patch",
        "model.ground_truth_matching_radius": "ground_truth_matching_radius",
        "coarse_matching.num_correspondences": "num_correspondences", "coarse_matching.num_targets": "num_targets"}
EXPERIMENTS = {"3dmatch": "geotransformer.3dmatch.stage4.gse.k3.max.oacl.stage2.sinkhorn",
               "kitti": "geotransformer.kitti.stage5.gse.k3.max.oacl.stage2.sinkhorn"}


@pytest.mark.parametrize("preset", sorted(UPSTREAM))
def test_paper_presets_are_upstreams_configs(preset):
    cfg = MODEL_CONFIGS[preset]
    for key, value in UPSTREAM[preset].items():
        assert getattr(cfg, OURS[key]) == pytest.approx(value), key
    assert cfg.num_blocks == 3  # upstream's ['self', 'cross'] * 3
    # the coarse level's voxel is the geometric embedding's distance unit on KITTI (4.8 m), as upstream's
    coarse_voxel = cfg.voxel_size * 2 ** (cfg.num_stages - 1)
    assert coarse_voxel == pytest.approx({"3dmatch": 0.2, "kitti": 4.8}[preset])


@pytest.mark.parametrize("size", sorted(SIZES))
def test_cpu_sizes_keep_kittis_matching_settings_and_two_blocks(size):
    kitti = size_for_preset(SIZES[size], "kitti")["train"]["model_overrides"]
    assert "topk" not in kitti and "num_stages" not in kitti  # upstream's
    assert kitti["acceptance_radius"] == UPSTREAM["kitti"]["fine_matching.acceptance_radius"]  # on upstream's grid
    assert kitti["voxel_size"] == UPSTREAM["kitti"]["backbone.init_voxel_size"]
    assert kitti["num_blocks"] == 2  # ours: the CPU sizes are smaller than the paper's


@pytest.mark.parametrize("size", sorted(SIZES))
def test_cpu_sizes_scale_upstreams_fine_level_lengths_with_their_voxel(size):
    # a coarser grid than upstream's 3DMatch one moves every fine point further from its true match: the GT
    # superpoint radius and the registration's acceptance radius keep upstream's ratio to the voxel (at 2x the
    # voxel and upstream's 0.1 m acceptance radius, the validation RR of both arms fell from 0.62 to 0.46)
    rooms = size_for_preset(SIZES[size], "3dmatch")["train"]["model_overrides"]
    scale = rooms["voxel_size"] / UPSTREAM["3dmatch"]["backbone.init_voxel_size"]
    for key in ("fine_matching.acceptance_radius", "model.ground_truth_matching_radius"):
        assert rooms[OURS[key]] == pytest.approx(scale * UPSTREAM["3dmatch"][key]), key


def _upstream_value(text: str, key: str) -> float:
    m = re.search(rf"^_C\.{re.escape(key)}\s*=\s*([0-9.]+)", text, re.M)
    assert m, f"{key} not in the config"
    return float(m.group(1))


SRC = os.environ.get("IMATCHER_GEOTRANSFORMER_SRC")


@pytest.mark.skipif(not SRC, reason="IMATCHER_GEOTRANSFORMER_SRC not set")
@pytest.mark.parametrize("preset", sorted(UPSTREAM))
def test_hand_copied_values_match_the_checkout(preset):
    text = (Path(SRC) / "experiments" / EXPERIMENTS[preset] / "config.py").read_text()
    for key, value in UPSTREAM[preset].items():
        assert _upstream_value(text, key) == pytest.approx(value), key

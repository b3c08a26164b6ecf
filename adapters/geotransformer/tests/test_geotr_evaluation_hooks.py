"""The runner's evaluation hooks: the fine matching's threshold per arm, and the patch's overhead timed apart."""

from __future__ import annotations

import math

import imatcher_geotransformer as geotr
import pytest
import torch


def _pair(n: int = 600):
    g = torch.Generator().manual_seed(0)
    u = torch.rand(n, 2, generator=g) * 1.5
    ref = torch.cat([torch.stack([u[:, 0], u[:, 1], torch.zeros(n)], 1)[: n // 2],
                     torch.stack([u[:, 0], torch.zeros(n), u[:, 1]], 1)[: n // 2]])  # fmt: skip
    a = 0.3
    rot = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    return ref, ref @ rot


TINY = {"voxel_size": 0.05, "hidden_dim": 16, "output_dim": 16, "num_neighbors": 8, "num_points_in_patch": 12,
        "num_correspondences": 16, "num_targets": 16, "ground_truth_matching_radius": 0.1}  # fmt: skip


def _model(matcher: str, **options):
    torch.manual_seed(0)
    net = geotr.build_model("3dmatch", **TINY).eval()
    geotr.patch(net, matcher, preset="3dmatch", feature_dim=16, k=4, **options)
    return net


@pytest.mark.parametrize("matcher", ["sinkhorn", "imatcher"])
def test_set_confidence_threshold_either_arm(matcher):
    net = _model(matcher)
    assert geotr.confidence_threshold_of(net) == 0.05
    geotr.set_confidence_threshold(net, 0.0)
    assert geotr.confidence_threshold_of(net) == 0.0 and net.fine_matching.confidence_threshold == 0.0
    ref, src = _pair()
    with torch.no_grad():
        geotr.estimate(net, src[None], ref[None])
    n0 = geotr.last_correspondences(net)[0][0].shape[0]
    geotr.set_confidence_threshold(net, 0.9)
    with torch.no_grad():
        geotr.estimate(net, src[None], ref[None])
    assert geotr.last_correspondences(net)[0][0].shape[0] < n0  # a higher threshold keeps fewer
    with pytest.raises(ValueError, match="value"):
        geotr.set_confidence_threshold(net, 1.0)


def test_the_patch_option_follows_the_setter():
    net = _model("imatcher", confidence_threshold=0.01)
    assert geotr.confidence_threshold_of(net) == 0.01
    geotr.set_confidence_threshold(net, 0.002)
    assert geotr.confidence_threshold_of(net) == 0.002


def test_evaluation_timing_measures_the_imatcher_patch_only():
    ref, src = _pair()
    for matcher, expect in (("imatcher", True), ("sinkhorn", False)):
        net = _model(matcher)
        with torch.no_grad(), geotr.evaluation_timing() as clock:
            geotr.estimate(net, src[None], ref[None])
        assert bool(clock) is expect and all(ms >= 0.0 for ms in clock)
        with torch.no_grad():  # closed: nothing is collected
            geotr.estimate(net, src[None], ref[None])
        assert bool(clock) is expect and len(clock) <= 1

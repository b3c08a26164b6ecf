"""A trained model.pt re-evaluated under other registration settings is the same network (``--load-dir``)."""

from __future__ import annotations

import pytest
import torch

from imatcher_core.experiments.compare.arms import load_model
from imatcher_core.experiments.io.checkpoint import save_checkpoint
from imatcher_core.experiments.train.build import build_patched_model
from imatcher_core.experiments.train.config import TrainConfig

TINY = {"voxel_size": 0.05, "hidden_dim": 16, "output_dim": 16, "num_blocks": 1, "num_points_in_patch": 8}


@pytest.fixture
def saved(tmp_path):
    cfg = TrainConfig(adapter="geotransformer", matcher="sinkhorn", preset="3dmatch", model_overrides=dict(TINY),
                      progress=False)  # fmt: skip
    torch.manual_seed(0)
    net, _ = build_patched_model(cfg)
    path = save_checkpoint(tmp_path / "model.pt", model=net, config=cfg.to_dict())
    return cfg, net, path


def test_an_evaluation_only_override_loads_the_same_weights_with_a_notice(saved):
    cfg, net, path = saved
    again = TrainConfig.from_dict({**cfg.to_dict(), "model_overrides": {**TINY, "acceptance_radius": 0.3}})
    with pytest.warns(UserWarning, match=r"trained with other settings \(model_overrides.acceptance_radius"):
        loaded, _ = load_model(path, again, torch.device("cpu"))
    assert loaded.fine_matching.acceptance_radius == 0.3  # the new setting is the one evaluated
    for name, value in net.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[name], value, rtol=0, atol=0)


def test_a_model_defining_override_is_still_another_model(saved):
    cfg, _, path = saved
    other = TrainConfig.from_dict({**cfg.to_dict(), "model_overrides": {**TINY, "hidden_dim": 32,
                                                                        "acceptance_radius": 0.3}})  # fmt: skip
    with pytest.raises(ValueError, match=r"is another model .*model_overrides.hidden_dim: 16 -> 32") as err:
        load_model(path, other, torch.device("cpu"))
    assert "acceptance_radius" not in str(err.value)  # named only what makes it another network

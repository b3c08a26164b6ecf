"""The matching-budget sweep (``benchmarks/matching_budgets/sweep.py``): every change builds the run it says it is."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from imatcher_core.matcher import IMatcherConfig


@pytest.fixture(scope="module")
def sweep(load_benchmark):
    return load_benchmark("matching_budgets/sweep.py")


def test_every_change_builds_a_valid_config(sweep, tmp_path, monkeypatch):
    monkeypatch.setattr("imatcher_core.experiments.train.radius.default_match_radius",
                        lambda train, factor: 0.1 * factor)
    bundle = SimpleNamespace(train=None)
    for change, (matcher, fields, mcfg, _, _) in sweep.CHANGES.items():
        cfg = sweep._config("dcp", change, 0, 1, tmp_path / change, bundle)
        assert cfg.matcher == matcher and cfg.adapter == "dcp", change
        built = IMatcherConfig(**cfg.matcher_config)  # a typo in an override fails here
        for key, value in mcfg.items():
            assert getattr(built, key) == value, (change, key)
        expected_threshold = 0.2 * fields["gap_threshold_scale"] if "gap_threshold_scale" in fields else None
        assert cfg.gap_threshold == expected_threshold, change


def test_the_smoothing_changes_reach_the_matcher(sweep, tmp_path):
    base = IMatcherConfig(**sweep._config("dcp", "default", 0, 1, tmp_path / "d", None).matcher_config)
    k6 = IMatcherConfig(**sweep._config("dcp", "k6", 0, 1, tmp_path / "k", None).matcher_config)
    no_gcnn = IMatcherConfig(**sweep._config("dcp", "no_gcnn", 0, 1, tmp_path / "g", None).matcher_config)
    assert (base.k, base.use_gcnn) == (12, True)  # the paper's TUD-L values
    assert (k6.k, k6.use_gcnn) == (6, True) and (no_gcnn.k, no_gcnn.use_gcnn) == (12, False)
    assert base.feature_dim == k6.feature_dim == no_gcnn.feature_dim == sweep.BASE_MATCHER_D["dcp"]


def test_a_sweep_on_other_models_renders_them_and_takes_the_presets_width(sweep, tmp_path):
    from imatcher_core.experiments.train.config import data_options_for, size_presets
    QUICK = size_presets()["quick"]

    models = str(tmp_path / "models")
    for adapter in ("dcp", "rpmnet"):
        pinned = sweep._config(adapter, "no_gcnn", 0, 1, tmp_path / "p", None)
        other = sweep._config(adapter, "no_gcnn", 0, 1, tmp_path / "o", None, models)
        assert data_options_for(pinned).synth_models_dir is None
        assert data_options_for(other).synth_models_dir == models
        assert data_options_for(other).eval_split == "val"  # still the validation split, never the test
        assert pinned.matcher_config["feature_dim"] == sweep.BASE_MATCHER_D[adapter]
        assert other.matcher_config["feature_dim"] == QUICK[adapter]["train"]["matcher_config"]["feature_dim"]
        assert other.matcher_config["use_gcnn"] is False and other.matcher == "imatcher"

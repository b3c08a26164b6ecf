"""Ground-truth rotations as datasets publish them: rounded ones projected, non-rotations refused, one rule."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch

from imatcher_core._checks import check_rigid_transform
from imatcher_core.data.errors import DatasetFormatError
from imatcher_core.data.validate import check_rigid_transforms, check_rotations
from imatcher_core.geometry import random_rotation
from imatcher_core.gt_rotation import (
    ROTATION_TOLERANCE,
    RotationProjectedWarning,
    RotationStats,
    repair_rotations,
)


def _ortho_error(r: np.ndarray) -> np.ndarray:
    r = np.asarray(r, dtype=np.float64)
    return np.abs(np.einsum("nji,njk->nik", r, r) - np.eye(3)).reshape(len(r), -1).max(axis=1)


def published_rotations(count: int, seed: int = 0, digits: int = 6, perturbation: float = 8e-3) -> tuple:
    """Exact rotations, and the same rounded to ``digits`` significant digits and perturbed.

    The perturbation is scaled per matrix so that the orthonormality error spreads up to about
    ``perturbation`` (BOP19 TUD-L's published poses: median 3.1e-3, largest 7.8e-3).
    """
    exact = random_rotation(count, generator=torch.Generator().manual_seed(seed)).numpy()
    rng = np.random.default_rng(seed)
    noise = rng.uniform(-1.0, 1.0, exact.shape)
    out = exact.copy()
    for i, target in enumerate(np.linspace(0.1, 1.0, count) * perturbation):
        trial = exact[i] + noise[i]
        err = _ortho_error(trial[None])[0]
        # the error grows about linearly with the noise for small noise: scale it to the target
        out[i] = exact[i] + noise[i] * (target / max(err, 1e-12))
    out = np.array([[float(f"{v:.{digits - 1}e}") for v in row] for row in out.reshape(count, 9)]).reshape(-1, 3, 3)
    return exact, out


class TestRule:
    def test_rounded_and_perturbed_rotations_become_exact(self):
        exact, published = published_rotations(50)
        errors = _ortho_error(published)
        assert errors.max() > 4e-3 and errors.max() < ROTATION_TOLERANCE  # what real TUD-L poses look like
        repair = repair_rotations(torch.from_numpy(published))
        assert not repair.refused.any() and bool(repair.projected.all())
        fixed = repair.rotations.numpy()
        assert _ortho_error(fixed).max() < 1e-12
        np.testing.assert_allclose(np.linalg.det(fixed), 1.0, atol=1e-12)
        # the nearest rotation: no farther from the published matrix than the true rotation is
        assert (np.linalg.norm(fixed - published, axis=(1, 2)) <= np.linalg.norm(exact - published, axis=(1, 2))
                + 1e-12).all()  # fmt: skip
        np.testing.assert_allclose(fixed, exact, atol=2e-2)

    def test_precise_rotations_are_kept_bit_for_bit(self):
        exact, eight_digits = published_rotations(20, digits=8, perturbation=0.0)
        repair = repair_rotations(torch.from_numpy(eight_digits))
        assert not repair.projected.any() and not repair.refused.any()
        assert np.array_equal(repair.rotations.numpy(), eight_digits)

    @pytest.mark.parametrize(
        ("make", "reason"),
        [
            (lambda r: r * 1.05, "not orthonormal"),
            (lambda r: r * np.array([1.0, 1.0, -1.0]), "a reflection"),
            (lambda r: np.zeros_like(r), "det <= 0"),
            (lambda r: np.full_like(r, np.nan), "non-finite"),
        ],
        ids=["scaled-5%", "reflection", "zeros", "nan"],
    )
    def test_non_rotations_are_refused(self, make, reason):
        exact, _ = published_rotations(3)
        bad = exact.copy()
        bad[1] = make(bad[1])
        repair = repair_rotations(torch.from_numpy(bad))
        assert repair.refused.tolist() == [False, True, False]
        assert reason in repair.reason(1)

    def test_stats_count_files_and_the_largest_error(self):
        stats = RotationStats()
        _, published = published_rotations(10)
        exact, _ = published_rotations(5)
        stats.add(repair_rotations(torch.from_numpy(published)))
        stats.add(repair_rotations(torch.from_numpy(exact)))
        stats.add(None)
        assert (stats.read, stats.projected, stats.files) == (15, 10, 1)
        assert stats.largest_error == pytest.approx(_ortho_error(published).max())
        assert "10 projected" in stats.describe()


class TestLoaderValidators:
    def test_check_rotations_projects_with_one_warning(self):
        _, published = published_rotations(30)
        with pytest.warns(RotationProjectedWarning, match=r"scene_gt.json: 30 of 30 rotation") as record:
            fixed, repair = check_rotations(published, "scene_gt.json", lambda i: f"image {i}: cam_R_m2c")
        assert len(record) == 1 and repair is not None and int(repair.projected.sum()) == 30
        assert _ortho_error(fixed).max() < 1e-12

    def test_check_rigid_transforms_keeps_translations_and_the_last_row(self):
        _, published = published_rotations(4)
        t = np.tile(np.eye(4), (4, 1, 1))
        t[:, :3, :3], t[:, :3, 3] = published, [[1.0, 2.0, 3.0]]
        with pytest.warns(RotationProjectedWarning):
            fixed, _ = check_rigid_transforms(t, "x.h5", lambda i: f"transforms, row {i}")
        assert np.array_equal(fixed[:, :3, 3], t[:, :3, 3]) and np.array_equal(fixed[:, 3], t[:, 3])
        assert _ortho_error(fixed[:, :3, :3]).max() < 1e-12

    def test_refusal_names_file_key_and_item(self):
        exact, _ = published_rotations(3)
        exact[2] = exact[2] * np.array([1.0, -1.0, 1.0])
        with pytest.raises(DatasetFormatError, match=r"scene_gt.json \[image 2: cam_R_m2c\]: .*a reflection"):
            check_rotations(exact, "scene_gt.json", lambda i: f"image {i}: cam_R_m2c")


class TestTensorBoundary:
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_near_rotations_are_projected_in_the_inputs_dtype(self, dtype):
        _, published = published_rotations(3)
        gt = torch.eye(4, dtype=dtype).repeat(3, 1, 1)
        gt[:, :3, :3] = torch.from_numpy(published).to(dtype)
        gt[:, :3, 3] = torch.tensor([0.1, -0.2, 0.3], dtype=dtype)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            fixed = check_rigid_transform(gt, f"gt_transform_{dtype}")
            check_rigid_transform(gt, f"gt_transform_{dtype}")
        assert sum(issubclass(w.category, RotationProjectedWarning) for w in caught) == 1  # once per name
        assert fixed.dtype == dtype and fixed is not gt
        r = fixed[:, :3, :3].double()
        eps = torch.finfo(dtype).eps
        assert float((r.transpose(1, 2) @ r - torch.eye(3, dtype=torch.float64)).abs().max()) < 16 * eps
        assert torch.equal(fixed[:, :3, 3], gt[:, :3, 3]) and torch.equal(fixed[:, 3], gt[:, 3])

    def test_exact_rotations_are_returned_as_they_are(self):
        gt = torch.eye(4).repeat(2, 1, 1)
        gt[:, :3, :3] = random_rotation(2, generator=torch.Generator().manual_seed(3)).float()
        assert check_rigid_transform(gt, "gt") is gt

    def test_scaled_matrices_stay_refused(self):
        gt = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
        gt[1, :3, :3] *= 1.02
        with pytest.raises(ValueError, match="batch item 1, its rotation block is not orthonormal"):
            check_rigid_transform(gt, "gt_transform")

    def test_matcher_uses_the_projected_ground_truth(self):
        from imatcher_core import IMatcher, IMatcherConfig

        _, published = published_rotations(2)
        gt = torch.eye(4, dtype=torch.float64).repeat(2, 1, 1)
        gt[:, :3, :3] = torch.from_numpy(published)
        with pytest.warns(RotationProjectedWarning):
            exact_gt = check_rigid_transform(gt, "the reference")
        g = torch.Generator().manual_seed(0)
        src, tgt = torch.rand(2, 30, 3, generator=g, dtype=torch.float64), torch.rand(2, 28, 3, generator=g,
                                                                                        dtype=torch.float64)
        fs, ft = torch.randn(2, 30, 16, generator=g, dtype=torch.float64), torch.randn(2, 28, 16, generator=g,
                                                                                         dtype=torch.float64)
        torch.manual_seed(0)
        matcher = IMatcher(IMatcherConfig(feature_dim=16, k=4)).double().train()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RotationProjectedWarning)
            a = matcher(src, tgt, fs, ft, gt_transform=gt).scores
        b = matcher(src, tgt, fs, ft, gt_transform=exact_gt).scores
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def _round_scene_gt(root, digits: int = 6, perturbation: float = 8e-3) -> int:
    """Rewrite every ``scene_gt.json`` under ``root`` with rotations rounded and perturbed as published."""
    count = 0
    for path in sorted(root.rglob("scene_gt.json")):
        data = json.loads(path.read_text())
        instances = [inst for insts in data.values() for inst in insts]
        rots = np.array([inst["cam_R_m2c"] for inst in instances], dtype=np.float64).reshape(-1, 3, 3)
        rng = np.random.default_rng(count)
        for inst, r in zip(instances, rots):
            noise = rng.uniform(-1.0, 1.0, (3, 3))
            noise *= rng.uniform(0.2, 1.0) * perturbation / _ortho_error((r + noise)[None])[0]
            inst["cam_R_m2c"] = [float(f"{v:.{digits - 1}e}") for v in (r + noise).reshape(-1)]
        path.write_text(json.dumps(data))
        count += len(instances)
    return count


@pytest.mark.slow
def test_a_bop_folder_with_published_rounding_loads_trains_and_evaluates(tmp_path):
    pytest.importorskip("learning3d")
    from imatcher_core.data.synthetic import write_synthetic_tudl
    from imatcher_core.experiments.compare.command import compare
    from imatcher_core.experiments.datasets.options import DataOptions
    from imatcher_core.experiments.datasets.resolve import resolve_data
    from imatcher_core.experiments.datasets.stats import rotation_stats
    from imatcher_core.experiments.train.config import TrainConfig

    torch.set_num_threads(1)
    root = write_synthetic_tudl(tmp_path / "tudl", num_frames_per_object=2, objects=[1, 2], seed=0,
                                image_size=(160, 120))  # fmt: skip
    total = _round_scene_gt(root)
    opts = DataOptions(num_src=32, num_tgt=32, train_split="test")
    with pytest.warns(RotationProjectedWarning, match="scene_gt.json"):
        bundle = resolve_data(f"tudl:{root}", opts)
    stats = rotation_stats(bundle.test)
    assert stats is not None and stats.projected == stats.read == total and 0 < stats.largest_error < 1e-2
    r = bundle.test[0]["transform"][:3, :3].double()
    assert float((r.T @ r - torch.eye(3, dtype=torch.float64)).abs().max()) < 1e-6  # float32 items, exact rotation

    base = TrainConfig(adapter="dcp", data=f"tudl:{root}", data_options=opts, epochs=1, batch_size=2,
                       model_overrides={"emb_dims": 16}, matcher_config={"feature_dim": 16, "k": 4},
                       progress=False)  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RotationProjectedWarning)
        res = compare(base, out_dir=tmp_path / "cmp", eval_batch_size=2)
    assert [r.name for r in res.results] == ["Sinkhorn", "iMatcher"]
    for result in res.results:
        assert len(result.per_pair["rre"]) == len(bundle.test)
        assert all(np.isfinite(result.per_pair["rre"]))


def test_reflections_and_scaled_poses_in_a_bop_folder_are_refused(tmp_path):
    from imatcher_core.data.synthetic import write_synthetic_tudl
    from imatcher_core.data.tudl import TUDLPairs

    root = write_synthetic_tudl(tmp_path / "tudl", num_frames_per_object=1, objects=[1], seed=0,
                                image_size=(160, 120))  # fmt: skip
    path = next(root.rglob("scene_gt.json"))
    original = path.read_text()
    for factor, reason in ((np.array([1.0, 1.0, -1.0]), "a reflection"), (1.03, "not orthonormal")):
        data = json.loads(original)
        key = next(iter(data))
        r = np.array(data[key][0]["cam_R_m2c"]).reshape(3, 3) * factor
        data[key][0]["cam_R_m2c"] = r.reshape(-1).tolist()
        path.write_text(json.dumps(data))
        with pytest.raises(DatasetFormatError, match=rf"scene_gt.json \[image {key}, instance 0: cam_R_m2c\]: "
                                                     rf"not a rotation matrix \({reason}"):  # fmt: skip
            TUDLPairs(root, split="test")

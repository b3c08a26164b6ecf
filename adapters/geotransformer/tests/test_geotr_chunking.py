"""Dense matching is independent of its chunking: in training h2's BatchNorm pools every patch of a call."""

from __future__ import annotations

import copy

import pytest
import torch
from imatcher_geotransformer import imatcher_dense_matching, patch

from imatcher_core.geometry import random_transform
from imatcher_core.matcher import IMatcher, IMatcherConfig

P, K_REF, K_SRC, C = 7, 10, 12, 16


def _patches(dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    ref = torch.rand(P, K_REF, 3, generator=g, dtype=dtype)
    src = torch.rand(P, K_SRC, 3, generator=g, dtype=dtype)
    ref_f = torch.randn(P, K_REF, C, generator=g, dtype=dtype)
    src_f = torch.randn(P, K_SRC, C, generator=g, dtype=dtype)
    ref_m = torch.rand(P, K_REF, generator=g) > 0.25
    src_m = torch.rand(P, K_SRC, generator=g) > 0.25
    ref_m[:, :6] = src_m[:, :6] = True  # more than k real points per patch
    gt = random_transform(1, dtype=dtype, generator=g)[0]
    return ref, src, ref_f, src_f, ref_m, src_m, gt


def _matcher(implementation="fused", dtype=torch.float64):
    torch.manual_seed(0)
    matcher = IMatcher(IMatcherConfig(feature_dim=C, k=4, num_groups=4, implementation=implementation)).to(dtype)
    with torch.no_grad():
        for name, buf in matcher.named_buffers():
            if name.endswith("running_mean"):
                buf.normal_()
            elif name.endswith("running_var"):
                buf.uniform_(0.5, 2.0)
    return matcher


def _train_step(matcher, inputs, chunk_size, gt, recompute=None):
    """S, the gradients of a loss on S (inputs and parameters) and the buffers after one training forward."""
    matcher = copy.deepcopy(matcher).train()
    ref, src, ref_f, src_f, ref_m, src_m = (t.clone().requires_grad_(t.is_floating_point()) for t in inputs)
    out = imatcher_dense_matching(matcher, ref, src, ref_f, src_f, ref_m, src_m, gt_transform=gt,
                                  chunk_size=chunk_size, recompute=recompute)
    weights = torch.linspace(0.5, 1.5, out.numel(), dtype=out.dtype).view_as(out)
    (out.clamp_min(-30) * weights).sum().backward()
    values = {"S": out.detach()}
    values.update({f"grad/{n}": t.grad for n, t in zip(("ref", "src", "ref_f", "src_f"), (ref, src, ref_f, src_f))})
    values.update({f"grad/{n}": p.grad for n, p in matcher.named_parameters()})
    values.update({f"buffer/{n}": b for n, b in matcher.named_buffers()})
    return values


def _assert_close(got, want, tol):
    assert got.keys() == want.keys()
    for key, b in want.items():
        a = got[key]
        if a is None or b is None:
            assert a is None and b is None, key
            continue
        if not a.is_floating_point():
            assert torch.equal(a, b), key
            continue
        err = (a - b).abs().max().item()
        assert err <= tol * max(1.0, b.abs().max().item()), f"{key}: {err:.3g}"


class TestChunkingIndependence:
    @pytest.mark.parametrize("implementation", ["fused", "reference"])
    @pytest.mark.parametrize("with_gt", [True, False], ids=["gt-warp", "procrustes"])
    def test_train_mode_equal_for_chunks_1_3_all(self, implementation, with_gt):
        matcher = _matcher(implementation)
        *inputs, gt = _patches()
        gt = gt if with_gt else None
        want = _train_step(matcher, inputs, P, gt)  # all patches in one chunk
        assert want["grad/ref_f"].abs().sum() > 0 and want["grad/compat.norms.0.weight"].abs().sum() > 0
        for chunk in (1, 3):
            _assert_close(_train_step(matcher, inputs, chunk, gt), want, 1e-10)

    @pytest.mark.parametrize("with_gt", [True, False], ids=["gt-warp", "procrustes"])
    def test_recomputed_edge_maps_give_the_unchunked_values_and_gradients(self, with_gt):
        """``recompute=True`` (checkpointed steps 1-3 per chunk) against one unchunked call that keeps every map."""
        matcher = _matcher()
        *inputs, gt = _patches()
        gt = gt if with_gt else None
        want = _train_step(matcher, inputs, P, gt, recompute=False)
        for chunk in (1, 3, None):  # None: the chunk size of the recompute budget
            _assert_close(_train_step(matcher, inputs, chunk, gt, recompute=True), want, 1e-10)

    def test_one_running_statistics_update_over_all_valid_points(self):
        matcher = _matcher()
        *inputs, gt = _patches()
        stats = []
        for chunk in (1, 3, P):
            trained = copy.deepcopy(matcher).train()
            norm = trained.compat.norms[0]
            imatcher_dense_matching(trained, *inputs, gt_transform=gt, chunk_size=chunk)
            assert int(norm.num_batches_tracked) == 1, chunk
            stats.append(torch.cat([norm.running_mean, norm.running_var]))
        for got in stats[1:]:  # one set of statistics over every real point, whatever the chunking
            torch.testing.assert_close(got, stats[0], rtol=1e-12, atol=1e-12)

    def test_eval_mode_equal_for_chunks_1_3_all(self):
        matcher = _matcher().eval()
        *inputs, gt = _patches(seed=1)
        with torch.no_grad():
            want = imatcher_dense_matching(matcher, *inputs, gt_transform=gt, chunk_size=P)
            for chunk in (1, 3):
                got = imatcher_dense_matching(matcher, *inputs, gt_transform=gt, chunk_size=chunk)
                torch.testing.assert_close(got, want, rtol=0, atol=1e-10)

    def test_the_comparison_can_fail(self):
        """Per-chunk BatchNorm statistics (the old behaviour) are caught."""
        matcher = _matcher()
        *inputs, gt = _patches()
        want = _train_step(matcher, inputs, P, gt)
        per_chunk = {}
        for start in (0, 3, 6):  # what the chunked loop used to do: one forward (and BatchNorm) per chunk
            sl = slice(start, start + 3)
            part = [t[sl] for t in inputs]
            per_chunk[start] = imatcher_dense_matching(matcher.train(), *part, gt_transform=gt, chunk_size=3)
        with pytest.raises(AssertionError):
            torch.testing.assert_close(torch.cat(list(per_chunk.values())), want["S"], rtol=0, atol=1e-10)

    def test_patched_model_training_independent_of_chunk_size(self, geotr_standin):
        """The stand-in GeoTransformer in training (float64): the fine scores, every gradient and buffer."""

        def step(chunk):
            torch.manual_seed(0)
            model = geotr_standin.create_model(geotr_standin.make_cfg())
            patch(model, k=3, chunk_size=chunk)
            model = model.double().train()
            out = model(_double(geotr_standin.make_batch(2)))
            scores = out["matching_scores"]
            assert scores.shape[0] > 3  # several chunks at chunk size 1 and 3
            scores.clamp_min(-30).sum().backward()
            values = {"S": scores.detach()}
            values.update({f"grad/{n}": p.grad for n, p in model.named_parameters()})
            values.update({f"buffer/{n}": b for n, b in model.named_buffers()})
            return values

        want = step(10**6)
        for chunk in (1, 3):
            _assert_close(step(chunk), want, 1e-10)


def _double(x):
    """``x`` with every floating tensor in float64 (dicts, lists and tuples walked)."""
    if isinstance(x, torch.Tensor):
        return x.double() if x.is_floating_point() else x
    if isinstance(x, dict):
        return {k: _double(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return type(x)(_double(v) for v in x)
    return x

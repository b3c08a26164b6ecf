"""The matcher without host synchronisation: no tensor read on the host, whole-graph ``torch.compile``.

Compilation is slow on a small CPU (inductor: minutes for this graph on 2 cores): the graph-break
count uses ``torch._dynamo.explain`` and the dynamic-shape test the ``eager`` backend (tracing
only), outputs and gradients are compared under ``aot_eager`` (AOT autograd, no code generation).
Inductor's outputs are compared with eager's by ``imatcher bench --compile`` (its ``max rel diff``).
"""

from __future__ import annotations

import copy

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from imatcher_core import IMatcher, IMatcherConfig

B, M, N, D, K = 2, 48, 40, 64, 6


class HostReads(TorchDispatchMode):
    """Counts the operators that read a tensor on the host (a sync on a GPU): ``.item()``/``bool()``,
    ``nonzero`` and boolean indexing (both need the data-dependent size)."""

    def __init__(self) -> None:
        super().__init__()
        self.reads: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):  # type: ignore[override]
        name = str(func.overloadpacket)
        boolean_index = name == "aten.index" and any(
            isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in (args[1] if len(args) > 1 else [])
        )
        if name in ("aten._local_scalar_dense", "aten.nonzero", "aten.masked_select") or boolean_index:
            self.reads.append(name)
        return func(*args, **(kwargs or {}))


def _inputs(masked: bool, dtype: torch.dtype = torch.float32, seed: int = 0) -> tuple[tuple, dict]:
    g = torch.Generator().manual_seed(seed)
    args = (
        torch.randn(B, M, 3, generator=g, dtype=dtype),
        torch.randn(B, N, 3, generator=g, dtype=dtype),
        torch.randn(B, M, D, generator=g, dtype=dtype).requires_grad_(),
        torch.randn(B, N, D, generator=g, dtype=dtype),
    )
    kwargs = {}
    if masked:
        src_mask, tgt_mask = torch.ones(B, M, dtype=torch.bool), torch.ones(B, N, dtype=torch.bool)
        src_mask[1, 40:] = False
        tgt_mask[0, 30:] = False
        kwargs = {"src_mask": src_mask, "tgt_mask": tgt_mask}
    return args, kwargs


def _matcher(training: bool, dtype: torch.dtype = torch.float32, **overrides) -> IMatcher:
    torch.manual_seed(0)
    return IMatcher(IMatcherConfig(feature_dim=D, k=K, **overrides)).to(dtype).train(training)


def _loss(out) -> torch.Tensor:
    return out.log_scores.exp().sum() + out.src_matchability.sum() + out.src_consistency.sum()


@pytest.mark.parametrize("training", [False, True], ids=["eval", "train"])
@pytest.mark.parametrize("masked", [False, True], ids=["unmasked", "masked"])
def test_validate_false_reads_no_tensor_on_the_host(training, masked):
    """Forward (and backward in training) with ``validate=False``: no ``.item()``, ``bool()``, ``nonzero``."""
    matcher = _matcher(training, validate=False)
    args, kwargs = _inputs(masked)
    with HostReads() as mode:
        out = matcher(*args, **kwargs)
        if training:
            _loss(out).backward()
    assert mode.reads == []


def test_validation_is_one_host_read():
    """``validate=True``: one fused read per call (finiteness, empty masks, coordinate scale together)."""
    args, kwargs = _inputs(masked=True)
    with HostReads() as mode:
        _matcher(training=False)(*args, **kwargs)
    assert len(mode.reads) == 1


def test_validate_false_skips_value_checks_only():
    args, _ = _inputs(masked=False)
    far = args[0] + 1e6  # float32 resolves 0.06 there: the coordinate-scale check rejects it
    with pytest.raises(ValueError, match="src_xyz lies"):
        _matcher(training=False)(far, *args[1:])
    _matcher(training=False, validate=False)(far, *args[1:])  # validated upstream: the caller's responsibility
    with pytest.raises(ValueError, match="src_feats must have shape"):  # shapes are always checked
        _matcher(training=False, validate=False)(args[0], args[1], args[2][:, :-1], args[3])


def test_zero_graph_breaks():
    """``torch._dynamo.explain`` finds one graph in eval and train, with and without masks."""
    for training in (False, True):
        for masked in (False, True):
            torch._dynamo.reset()
            args, kwargs = _inputs(masked)
            if training:
                kwargs["gt_transform"] = torch.eye(4).repeat(B, 1, 1)
            with torch.set_grad_enabled(training):  # eval as it runs: without autograd
                explanation = torch._dynamo.explain(_matcher(training))(*args, **kwargs)
            assert explanation.graph_break_count == 0, (training, masked, explanation.break_reasons[:3])
            assert explanation.graph_count == 1


def _assert_results_close(got, want, **tol) -> None:
    for name, value in want.to_dict().items():
        if value.is_floating_point():
            torch.testing.assert_close(got.to_dict()[name], value, msg=name, **tol)
        else:
            assert torch.equal(got.to_dict()[name], value), name


@pytest.mark.slow
def test_fullgraph_training_step_equals_eager():
    """``fullgraph=True`` in training, masked, float64 (AOT autograd): outputs and every gradient as eager."""
    torch._dynamo.reset()
    eager = _matcher(training=True, dtype=torch.float64)
    compiled_module = copy.deepcopy(eager)
    compiled = torch.compile(compiled_module, fullgraph=True, backend="aot_eager")
    args, kwargs = _inputs(masked=True, dtype=torch.float64)
    args_c = tuple(a.detach().clone().requires_grad_(a.requires_grad) for a in args)
    want, got = eager(*args, **kwargs), compiled(*args_c, **kwargs)
    _assert_results_close(got, want)
    _loss(want).backward()
    _loss(got).backward()
    torch.testing.assert_close(args_c[2].grad, args[2].grad)
    for (name, p_eager), p_compiled in zip(eager.named_parameters(), compiled_module.parameters(), strict=True):
        if p_eager.grad is not None:
            torch.testing.assert_close(p_compiled.grad, p_eager.grad, msg=name)
    for (name, b_eager), b_compiled in zip(eager.named_buffers(), compiled_module.buffers(), strict=True):
        torch.testing.assert_close(b_compiled, b_eager, msg=name)  # h2's running statistics


def test_dynamic_shapes_compile_once():
    """``dynamic=True``: new sizes (B >= 2, as PyTorch specialises sizes 0 and 1) reuse the one traced graph."""
    from torch._dynamo.testing import CompileCounter

    torch._dynamo.reset()
    counter = CompileCounter()
    compiled = torch.compile(_matcher(training=False), fullgraph=True, dynamic=True, backend=counter)
    with torch.no_grad():
        for b, m, n in ((2, 48, 40), (3, 56, 44), (2, 64, 70)):
            compiled(torch.randn(b, m, 3), torch.randn(b, n, 3), torch.randn(b, m, D), torch.randn(b, n, D))
    assert counter.frame_count == 1


def test_compile_matchers_compiles_every_matcher_of_a_model_in_place():
    """The one-liner after any adapter's ``patch``: the matchers' calls compiled, their state unchanged."""
    from imatcher_core.plugin import compile_matchers

    torch._dynamo.reset()
    model = torch.nn.ModuleDict({"head": _matcher(training=False), "other": torch.nn.Linear(2, 2)})
    keys = set(model.state_dict())
    args, kwargs = _inputs(masked=False)
    with torch.no_grad():
        want = model["head"](*args, **kwargs)
        assert compile_matchers(model, backend="eager") == 1
        got = model["head"](*args, **kwargs)
    assert set(model.state_dict()) == keys
    assert model["head"]._compiled_call_impl is not None
    _assert_results_close(got, want)


def test_sinkhorn_layers_and_helpers_compile_without_graph_breaks():
    """The Sinkhorn layers, the dustbin helper and the weighted Procrustes: value checks skipped while tracing."""
    from imatcher_core.assignment import unassigned_log_scores
    from imatcher_core.geometry import weighted_procrustes
    from imatcher_core.sinkhorn import LearnableLogOptimalTransport, log_optimal_transport, rpm_sinkhorn

    scores = torch.randn(2, 20, 24)
    rows, cols = torch.ones(2, 20, dtype=torch.bool), torch.ones(2, 24, dtype=torch.bool)
    rows[0, 15:] = False
    cases = [
        (LearnableLogOptimalTransport(5), (scores, rows, cols)),
        (lambda x: rpm_sinkhorn(x, 5), (scores,)),
        (lambda x: log_optimal_transport(x, torch.tensor(1.0), 5), (scores,)),
        (unassigned_log_scores, (scores, rows, cols)),
        (weighted_procrustes, (torch.randn(2, 30, 3), torch.randn(2, 30, 3), torch.rand(2, 30))),
    ]
    for fn, args in cases:
        torch._dynamo.reset()
        assert torch._dynamo.explain(fn)(*args).graph_break_count == 0, fn

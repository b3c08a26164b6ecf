"""The CPU-speed benchmark scripts' helpers: the per-instance layer timer, GEMM time inside a profiled region,
and the before/after run against a git commit."""

from __future__ import annotations

import importlib
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import nn
from torch.profiler import ProfilerActivity, profile, record_function

SCRIPTS = Path(__file__).resolve().parents[1] / "benchmarks" / "cpu_speed"


@pytest.fixture
def scripts(monkeypatch):
    """The scripts as modules (they import each other as siblings)."""
    monkeypatch.syspath_prepend(str(SCRIPTS))
    return importlib.import_module("bench_pipelines"), importlib.import_module("bench_before_after")


class _Layer(nn.Module):
    def match(self, x: torch.Tensor, scale: float = 2.0) -> torch.Tensor:
        return x * scale


def test_layer_timer_wraps_one_instance(scripts):
    bench_pipelines, _ = scripts
    timed, other = _Layer(), _Layer()
    timer = bench_pipelines.LayerTimer(timed)
    x = torch.ones(3)
    assert torch.equal(timed.match(x, scale=3.0), x * 3.0)  # same result, arguments passed through
    first = timer.take()
    assert first > 0.0 and timer.take() == 0.0  # take() resets
    assert "match" not in vars(other) and _Layer.match is not timed.match  # the class and other instances untouched
    other.match(x)
    assert timer.take() == 0.0


def test_layer_time_per_pipeline_call(scripts):
    """Several match calls per pipeline call (RPMNet's iterations) sum per pipeline call; the warm-up is left out."""
    bench_pipelines, _ = scripts
    timer = bench_pipelines.LayerTimer(_Layer())
    timer.calls.extend([9.0, 9.0, 1.0, 2.0, 3.0, 4.0])  # 3 pipeline calls of 2 matches each
    assert timer.per_pipeline_call(3) == [3.0, 7.0] and timer.calls == []
    timer.calls.extend([1.0, 2.0, 3.0])
    with pytest.raises(RuntimeError, match="3 match calls in 2 pipeline calls"):
        timer.per_pipeline_call(2)


def test_gemm_time_counts_only_the_region(scripts):
    bench_pipelines, _ = scripts
    label = bench_pipelines.LayerTimer.LABEL
    a = torch.randn(64, 64)
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        a @ a  # outside: not counted
        with record_function(label):
            torch.mm(a, a)
            (a + 1.0).sum()  # inside, but no GEMM
    events = prof.events()
    inside = bench_pipelines.gemm_ms_inside(events, label)
    mm = [e for e in events if e.name == "aten::mm"]
    assert len(mm) == 2
    in_region = [e for e in mm if e.cpu_parent is not None and e.cpu_parent.name != "aten::matmul"]
    assert inside == pytest.approx(sum(e.self_cpu_time_total for e in in_region) / 1e3)
    assert inside < sum(e.self_cpu_time_total for e in mm) / 1e3
    assert bench_pipelines.gemm_ms_inside(events, "no such region") == 0.0


def test_tensors_flattens_nested_outputs(scripts):
    _, before_after = scripts
    t = [torch.zeros(1), torch.ones(2), torch.full((3,), 2.0)]

    class Result:
        def __init__(self) -> None:
            self.scores, self.extra = t[1], {"x": (t[2],)}

    got = before_after.tensors([t[0], Result(), "not a tensor"])
    assert [g.numel() for g in got] == [1, 2, 3]


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_before_after_against_head(scripts, capsys, monkeypatch):
    """HEAD's package under another name gives the same outputs as the checkout (in a clean one: the same code)."""
    _, before_after = scripts
    monkeypatch.setattr(sys, "path", list(sys.path))  # import_before prepends its scratch folder
    root = SCRIPTS.parents[1]
    inside = subprocess.run(["git", "-C", str(root), "rev-parse", "--verify", "HEAD"], capture_output=True)
    if inside.returncode != 0:
        pytest.skip("not a git checkout")
    dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "imatcher_core"], capture_output=True,
                           text=True).stdout.strip()  # fmt: skip
    try:
        before_after.main(["--before", "HEAD", "matcher", "--batch", "2", "--points", "16", "--dim", "8",
                           "--rounds", "1", "--threads", "1"])  # fmt: skip
    finally:  # the extracted copy is gone with its scratch folder
        for name in [n for n in sys.modules if n.split(".")[0] == before_after.BEFORE]:
            del sys.modules[name]
    out = capsys.readouterr().out
    assert "before = HEAD" in out and "| matcher B=2 M=16 N=16 d=8 |" in out
    if not dirty:
        assert "bit-identical: True" in out

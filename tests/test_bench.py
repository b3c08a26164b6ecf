"""``imatcher bench``: the grid, the round-robin timing and the table (no timing assertions)."""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys

import pytest
import torch

from imatcher_core.experiments.bench import matcher as bench
from imatcher_core.experiments.bench import timing


def test_grid_rows_and_table(tmp_path):
    rows = bench.run_benchmark([16], [8], [2], [3], k=3, repeats=2, progress=False)
    methods = [(r.method, r.iters) for r in rows]
    assert methods == [
        ("IMatcher", None),
        ("rpm_sinkhorn", 3),
        ("log_optimal_transport", 3),
        ("LearnableLogOptimalTransport", 3),
    ]
    for r in rows:
        assert (r.batch, r.points, r.dim) == (2, 16, 8)
        assert r.forward_ms > 0 and r.forward_backward_ms > 0
        assert r.forward_peak_mb > 0 and r.forward_backward_peak_mb >= r.forward_peak_mb * 0.5
    table = bench.format_table(rows).splitlines()
    assert len(table) == 2 + len(rows)
    assert table[2].endswith("| 1.00 | 1.00 |")  # IMatcher against itself


def test_round_robin_interleaves_methods():
    calls: list[str] = []

    def fn(name):
        def call():
            calls.append(name)
            return torch.zeros(())

        return call

    times = timing.round_robin_times([fn("a"), fn("b")], torch.device("cpu"), repeats=3, backward=False)
    assert len(times) == 2 and all(len(t) == 3 and min(t) >= 0 for t in times)
    # one warm-up each, then alternating pairs: an untimed call of the method, then its timed call
    assert calls == ["a", "b"] + ["a", "a", "b", "b"] * 3
    calls.clear()
    times = timing.round_robin_times([fn("a"), fn("b")], torch.device("cpu"), repeats=3, backward=False,
                                     alternate=True)  # fmt: skip
    assert calls == ["a", "b", *["a", "a", "b", "b"], *["b", "b", "a", "a"], *["a", "a", "b", "b"]]
    assert all(len(t) == 3 for t in times)  # each method's times stay in its own list


def test_paired_ratios_cancel_a_shared_drift():
    """Rounds that are all 3x slower for every method (a busy machine) leave the paired ratio alone."""
    imatcher = [1.0, 3.0, 1.0, 3.0, 3.0]
    other = [2.0, 6.0, 2.0, 6.0, 6.0]
    assert timing.paired_ratios([imatcher, other]) == [1.0, 0.5]
    # the machine slows down after round 2 (IMatcher's round 3 still ran fast): the ratio of the
    # medians would read 1 / 6, the paired ratio keeps 0.5
    assert timing.paired_ratios([[1.0, 1.0, 1.0, 3.0, 3.0], [2.0, 2.0, 6.0, 6.0, 6.0]])[1] == 0.5
    rows = [
        bench.BenchRow(1, 8, 4, "IMatcher", None, 2.0, 4.0, 1.0, 1.0, 1.0, 1.0),
        bench.BenchRow(1, 8, 4, "x", 5, 4.0, 4.0, 1.0, 1.0, 0.4, 0.9),
        bench.BenchRow(1, 8, 4, "y", 5, 4.0, 8.0, 1.0, 1.0),  # no paired ratio: ratio of medians
    ]
    table = bench.format_table(rows).splitlines()
    assert table[3].endswith("| 0.40 | 0.90 |") and table[4].endswith("| 0.50 | 0.50 |")


def test_peak_memory_counts_new_tensors_only():
    keep = torch.zeros(1 << 20)  # 4 MiB that exists before: not counted
    with bench.PeakMemory() as tracker:
        a = torch.ones(1 << 18)  # 1 MiB
        b = a * 2  # 1 MiB more
        del a, b
        c = torch.ones(1 << 17)  # 0.5 MiB, after both were freed
    assert tracker.peak == 2 * (1 << 20)
    assert keep.numel() and c.numel()


def test_cli_writes_jsonl_and_plot(tmp_path, capsys):
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    out, figure = tmp_path / "rows.jsonl", tmp_path / "bench.png"
    args = parser.parse_args(
        ["--sizes", "12,16", "--dims", "8", "--batches", "1", "--iters", "2", "--k", "3", "--repeats", "1",
         "--jsonl", str(out), "--plot", str(figure), "--allocator", "system"]
    )  # fmt: skip
    assert bench.run(args) == 0
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    assert lines[0]["method"] == "IMatcher" and len(lines) == 8
    printed = capsys.readouterr().out
    assert "IMatcher/this fwd" in printed and "allocator: system" in printed
    assert figure.stat().st_size > 10_000 and f"plot: {figure}" in printed


def test_cli_methods_and_threads(capsys):
    """``--methods`` keeps IMatcher and the named Sinkhorns only; ``--threads`` sets torch's intra-op threads."""
    parser = argparse.ArgumentParser()
    bench.add_arguments(parser)
    threads = torch.get_num_threads()
    args = parser.parse_args(
        ["--sizes", "12", "--dims", "8", "--batches", "1", "--iters", "2,3", "--k", "3", "--repeats", "1",
         "--methods", "log_optimal_transport", "--threads", "1"]
    )  # fmt: skip
    try:
        assert bench.run(args) == 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| 1 |")]
    assert [row.split("|")[4].strip() for row in rows] == ["IMatcher", "log_optimal_transport", "log_optimal_transport"]
    with pytest.raises(SystemExit):
        parser.parse_args(["--methods", "sinkhorn"])
    with pytest.raises(ValueError, match="unknown methods"):
        bench.run_benchmark([12], [8], [1], [2], k=3, repeats=1, progress=False, methods=("nope",))


_GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

_FAULTS_AFTER_RETAIN = """
import resource, torch
from imatcher_core.experiments.bench.matcher import retain_freed_memory

def faults():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(5):
        big, mid = torch.ones(8 << 20), torch.ones(600_000)  # 32 MB and 2.4 MB, freed each round
        del big, mid
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before

faults()
default = faults()
assert retain_freed_memory()
faults()
print(default, faults())
"""


@pytest.mark.skipif(not _GLIBC, reason="mallopt is glibc's")
def test_retain_freed_memory_stops_page_fault_churn():
    """In a process of its own (the setting is process-wide): glibc's defaults refault freed blocks, retain does not."""
    done = subprocess.run([sys.executable, "-c", _FAULTS_AFTER_RETAIN], capture_output=True, text=True, check=True)
    default, retained = map(int, done.stdout.split())
    assert default > 1000  # 32 MB blocks are mapped and unmapped every round by default
    assert retained < 100


def test_matmul_precision_is_restored():
    rows = bench.run_benchmark([16], [8], [1], [2], k=3, repeats=1, progress=False, matmul_precision="medium")
    assert len(rows) == 4
    assert torch.get_float32_matmul_precision() == "highest"


def test_plot_groups_rows_per_panel_and_writes_a_png(tmp_path):
    from PIL import Image

    def row(b, m, d, method, iters, fwd):
        return bench.BenchRow(b, m, d, method, iters, fwd, 2 * fwd, 1.0, 1.0)

    rows = [
        row(1, 768, 256, "IMatcher", None, 50.0),
        row(1, 256, 256, "IMatcher", None, 9.0),
        row(1, 768, 256, "log_optimal_transport", 100, 80.0),
        row(1, 256, 256, "log_optimal_transport", 100, 8.0),
        row(8, 256, 96, "IMatcher", None, 30.0),
        row(8, 256, 96, "log_optimal_transport", 100, 60.0),
    ]
    curves = bench._curves(rows, "forward_backward_ms")
    assert sorted(curves) == [(1, 256), (8, 96)]
    assert curves[(1, 256)] == {
        "IMatcher": [(256, 18.0), (768, 100.0)],  # sorted by M
        "log_optimal_transport (100 it.)": [(256, 16.0), (768, 160.0)],
    }
    assert [bench._minor_tick_label(v, 0) for v in (0.2, 0.4, 3.0, 50.0, 70.0)] == ["0.2", "", "3", "50", ""]
    path = bench.plot_rows(rows, str(tmp_path / "bench.png"))
    with Image.open(path) as image:
        assert image.format == "PNG" and image.width > image.height > 300  # two panels side by side


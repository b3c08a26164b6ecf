"""Sharded sampling, and a 2-process DistributedDataParallel run on CPU (gloo) whose ranks agree."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import pytest
import torch

from imatcher_core.experiments.train.distributed import EpochSampler, init_distributed


def test_epoch_sampler_shards_partition_each_epoch():
    shards = [EpochSampler(10, num_replicas=3, rank=r, seed=4) for r in range(3)]
    for epoch in (0, 1):
        for s in shards:
            s.set_epoch(epoch)
        orders = [list(s) for s in shards]
        assert all(len(o) == 4 for o in orders)  # ceil(10 / 3), padded by wrapping
        assert set().union(*orders) == set(range(10))
    a, b = EpochSampler(10, seed=4), EpochSampler(10, seed=4)
    a.set_epoch(1)
    b.set_epoch(2)
    assert list(a) != list(b)
    full = list(a)
    a.set_epoch(1, skip=6)
    assert list(a) == full[6:] and len(a) == 4


def test_single_process_needs_no_process_group(monkeypatch):
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    info = init_distributed("cpu")
    assert (info.rank, info.world_size, info.distributed, info.is_main) == (0, 1, False, True)


WORKER = textwrap.dedent(
    """
    import os, sys, torch
    torch.set_num_threads(1)
    from imatcher_core.experiments.train.distributed import cleanup_distributed
    from imatcher_core.experiments.testing import tiny_train_config
    from imatcher_core.experiments.train.loop import train

    out, cache = sys.argv[1], sys.argv[2]
    cfg = tiny_train_config(cache, out, epochs=1, batch_size=2, device="cpu", data_options={"max_rotation_deg": None})
    result = train(cfg)
    rank = int(os.environ["RANK"])
    torch.save({k: v.detach().clone() for k, v in result.model.named_parameters()}, f"{out}/rank{rank}.pt")
    cleanup_distributed()
    """
)


@pytest.mark.slow
def test_two_rank_ddp_on_cpu_agrees(tmp_path):
    pytest.importorskip("learning3d")
    script = tmp_path / "worker.py"
    script.write_text(WORKER)
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", str(script),
           str(out), str(tmp_path / "cache")]  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    p0 = torch.load(out / "rank0.pt", weights_only=True)
    p1 = torch.load(out / "rank1.pt", weights_only=True)
    assert p0.keys() == p1.keys() and len(p0) > 0
    for k in p0:
        assert torch.equal(p0[k], p1[k]), k
    # rank 0 alone wrote the log: one epoch, both ranks' pairs (8 pairs, 2 ranks x 2 steps x 2)
    lines = (out / "metrics.jsonl").read_text().splitlines()
    assert len(lines) == 1 and '"world_size": 2' in lines[0]
    ck = torch.load(out / "checkpoints" / "last.pt", weights_only=True)
    assert len(ck["rng_per_rank"]) == 2
    # training moved the weights away from their initial values
    from imatcher_core.experiments.datasets.options import DataOptions
    from imatcher_core.experiments.train.build import build_patched_model
    from imatcher_core.experiments.train.config import TrainConfig

    init, _ = build_patched_model(TrainConfig(adapter="dcp", model_overrides={"emb_dims": 16},
                                              matcher_config={"feature_dim": 16, "k": 4},
                                              data_options=DataOptions(num_src=32)))  # fmt: skip
    moved = [k for k, v in init.named_parameters() if not torch.equal(v, p0[k])]
    assert moved

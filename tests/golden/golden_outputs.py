"""Fixed-input outputs of the matcher and of every adapter, for checking that a refactor changes nothing.

``python tests/golden/golden_outputs.py record`` writes ``outputs.json`` beside this file: for each
array its shape, dtype, the SHA-256 of its bytes (bit identity) and four fixed random projections
(a float fingerprint). ``python tests/golden/golden_outputs.py check`` recomputes and lists every
array that is not bit-identical. ``tests/test_golden.py`` runs the check in the suite:
bit-identical where the recording machine's torch version and CPU capability match, the
projections within a float tolerance elsewhere (another BLAS kernel may round differently).

Only public entry points are used (``imatcher_core.IMatcher``, the adapters' ``patch``), so the
same script runs unchanged before and after a change of internal layout.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import json
import sys
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import torch

from imatcher_core.plugin.testing import isolated_import_path, load_module

HERE = Path(__file__).resolve().parent
ADAPTERS = HERE.parents[1] / "adapters"
OUTPUTS = HERE / "outputs.json"


def machine_fingerprint() -> dict[str, str]:
    """What decides whether two runs can be bit-identical: torch version and the CPU kernels it picks."""
    return {"torch": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability()}


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().copy()


def _cloud_pair(b: int, m: int, n: int, d: int, dtype: torch.dtype, seed: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    src = torch.rand(b, m, 3, generator=g, dtype=dtype)
    tgt = torch.rand(b, n, 3, generator=g, dtype=dtype)
    fs = torch.randn(b, m, d, generator=g, dtype=dtype)
    ft = torch.randn(b, n, d, generator=g, dtype=dtype)
    angle = 0.3
    c, s = np.cos(angle), np.sin(angle)
    gt = torch.eye(4, dtype=dtype).repeat(b, 1, 1)
    gt[:, :3, :3] = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=dtype)
    gt[:, :3, 3] = torch.tensor([0.1, -0.2, 0.05], dtype=dtype)
    return src, tgt, fs, ft, gt


_RESULT_FIELDS = (
    "scores", "log_scores", "initial_scores", "src_matchability", "tgt_matchability", "src_consistency",
    "tgt_consistency", "pre_alignment", "pre_alignment_valid", "src_pairs", "tgt_pairs",
)  # fmt: skip


def matcher_outputs() -> Iterator[tuple[str, np.ndarray]]:
    """IMatcher forward (train and eval, with and without masks, every ablation row) and gradients."""
    from imatcher_core import IMatcher, IMatcherConfig

    for dtype in (torch.float32, torch.float64):
        dname = str(dtype).split(".")[-1]
        for row in ("a", "b", "c", "d", "e"):
            for masked in (False, True):
                for mode in ("train", "eval"):
                    torch.manual_seed(0)
                    cfg = IMatcherConfig.ablation(row, feature_dim=32, k=5, input_dim=24)
                    matcher = IMatcher(cfg).to(dtype).train(mode == "train")
                    src, tgt, fs, ft, gt = _cloud_pair(2, 40, 33, 24, dtype, seed=7)
                    kwargs: dict = {"gt_transform": gt if mode == "train" and row == "e" else None}
                    if masked:
                        src_mask = torch.ones(2, 40, dtype=torch.bool)
                        tgt_mask = torch.ones(2, 33, dtype=torch.bool)
                        src_mask[1, 31:] = False
                        tgt_mask[0, 25:] = False
                        kwargs.update(src_mask=src_mask, tgt_mask=tgt_mask)
                    fs.requires_grad_(mode == "train")
                    ft.requires_grad_(mode == "train")
                    with torch.set_grad_enabled(mode == "train"):
                        out = matcher(src, tgt, fs, ft, **kwargs)
                    key = f"matcher/{dname}/{row}/{'masked' if masked else 'full'}/{mode}"
                    for name in _RESULT_FIELDS:
                        yield f"{key}/{name}", _np(getattr(out, name))
                    if mode == "train":
                        weights = torch.linspace(0.5, 1.5, out.scores.numel(), dtype=dtype).view_as(out.scores)
                        loss = (out.log_scores.clamp_min(-50) * weights).sum() + out.src_matchability.sum()
                        loss.backward()
                        yield f"{key}/grad_src_feats", _np(fs.grad)
                        yield f"{key}/grad_tgt_feats", _np(ft.grad)
                        for pname, p in matcher.named_parameters():
                            if p.grad is not None:
                                yield f"{key}/grad/{pname}", _np(p.grad)
                        for bname, buf in matcher.named_buffers():
                            yield f"{key}/buffer/{bname}", _np(buf)


def dcp_outputs() -> Iterator[tuple[str, np.ndarray]]:
    """learning3d DCP patched with each matcher: eval pose, train gap loss and its gradients."""
    import imatcher_dcp
    from learning3d.models import DCP, DGCNN

    src, tgt, _, _, gt = _cloud_pair(2, 48, 48, 3, torch.float32, seed=3)
    for matcher in ("softmax", "sinkhorn", "imatcher"):
        torch.manual_seed(0)
        net = DCP(feature_model=DGCNN(emb_dims=32))
        imatcher_dcp.patch(net, matcher, k=4, feature_dim=32)
        net.eval()
        with torch.no_grad():
            yield f"dcp/{matcher}/eval/transform", _np(imatcher_dcp.estimate(net, src, tgt))
        net.train()
        imatcher_dcp.set_ground_truth(net, gt)
        imatcher_dcp.estimate(net, src, tgt)
        loss = imatcher_dcp.gap_loss(net, gt, threshold=0.1)
        loss.backward()
        yield f"dcp/{matcher}/train/loss", _np(loss)
        for pname, p in net.named_parameters():
            if p.grad is not None and ("imatcher" in pname or pname.startswith("emb_nn.conv1")):
                yield f"dcp/{matcher}/train/grad/{pname}", _np(p.grad)


def rpmnet_outputs() -> Iterator[tuple[str, np.ndarray]]:
    """learning3d RPMNet patched with each matcher: eval pose, train gap loss and its gradients."""
    import imatcher_rpmnet
    from learning3d.models import PPFNet, RPMNet

    g = torch.Generator().manual_seed(5)
    d = torch.randn(2, 40, 3, generator=g)
    pts = d / d.norm(dim=-1, keepdim=True) * torch.tensor([0.5, 0.3, 0.15])
    normals = pts / torch.tensor([0.5, 0.3, 0.15]) ** 2
    normals = normals / normals.norm(dim=-1, keepdim=True)
    _, _, _, _, gt = _cloud_pair(2, 4, 4, 3, torch.float32, seed=5)
    tgt = pts @ gt[:, :3, :3].transpose(1, 2) + gt[:, None, :3, 3]
    tgt_n = normals @ gt[:, :3, :3].transpose(1, 2)
    src6, tgt6 = torch.cat([pts, normals], -1), torch.cat([tgt, tgt_n], -1)
    for matcher in ("sinkhorn", "imatcher"):
        torch.manual_seed(0)
        net = RPMNet(feature_model=PPFNet(emb_dims=32, radius=0.5, num_neighbors=8))
        imatcher_rpmnet.patch(net, matcher, k=4, feature_dim=32)
        net.eval()
        with torch.no_grad():
            yield f"rpmnet/{matcher}/eval/transform", _np(imatcher_rpmnet.estimate(net, src6, tgt6, max_iterations=2))
        net.train()
        imatcher_rpmnet.set_ground_truth(net, gt)
        imatcher_rpmnet.estimate(net, src6, tgt6, max_iterations=2)
        loss = imatcher_rpmnet.gap_loss(net, gt, threshold=0.1)
        loss.backward()
        yield f"rpmnet/{matcher}/train/loss", _np(loss)
        for pname, p in net.named_parameters():
            if p.grad is not None and "imatcher" in pname:
                yield f"rpmnet/{matcher}/train/grad/{pname}", _np(p.grad)


def geotransformer_outputs() -> Iterator[tuple[str, np.ndarray]]:
    """The GeoTransformer stand-in patched with each matcher: eval outputs, train fine scores' gradients."""
    import imatcher_geotransformer

    root = ADAPTERS / "geotransformer" / "tests" / "standin"
    with isolated_import_path(root, ("geotransformer",)):
        model_mod = load_module(root / "experiments" / "geotransformer.standin" / "model.py", "golden_geotr_model")
        for matcher in ("sinkhorn", "imatcher"):
            torch.manual_seed(0)
            model = model_mod.create_model(model_mod.make_cfg()).eval()
            imatcher_geotransformer.patch(model, matcher, k=3, chunk_size=2)
            batch = model_mod.make_batch(1)
            with torch.no_grad():
                out = model(batch)
            for key in ("matching_scores", "estimated_transform", "ref_corr_points", "src_corr_points"):
                if key in out:
                    yield f"geotransformer/{matcher}/eval/{key}", _np(out[key])
            if matcher == "imatcher":
                model.train()
                out = model(model_mod.make_batch(2))
                scores = out["matching_scores"]
                scores.clamp_min(-50).sum().backward()
                for pname, p in model.named_parameters():
                    if p.grad is not None and "imatcher" in pname:
                        yield f"geotransformer/{matcher}/train/grad/{pname}", _np(p.grad)


def logdesc_outputs() -> Iterator[tuple[str, np.ndarray]]:
    """The LoGDesc stand-in patched with each matcher (float64): eval outputs, train score gradients."""
    import imatcher_logdesc

    root = ADAPTERS / "logdesc" / "tests" / "standin"
    with isolated_import_path(root, ("models",)):
        mod = importlib.import_module("models.LoGDesc_reg")
        for matcher in ("sinkhorn", "imatcher"):
            torch.manual_seed(0)
            model = mod.LoGDesc_reg({"descriptor_dim": 12}).double().eval()
            imatcher_logdesc.patch(model, matcher, k=4)
            with torch.no_grad():
                out = model(mod.make_batch(1))
            for key in ("scores", "matches0", "matches1", "matching_scores0", "matching_scores1"):
                yield f"logdesc/{matcher}/eval/{key}", _np(out[key])
            if matcher == "imatcher":
                model.train()
                out = model(mod.make_batch(2))
                out["scores"].clamp_min(-50).sum().backward()
                for pname, p in model.named_parameters():
                    if p.grad is not None and "imatcher" in pname:
                        yield f"logdesc/{matcher}/train/grad/{pname}", _np(p.grad)


GROUPS: dict[str, Callable[[], Iterator[tuple[str, np.ndarray]]]] = {
    "matcher": matcher_outputs,
    "dcp": dcp_outputs,
    "rpmnet": rpmnet_outputs,
    "geotransformer": geotransformer_outputs,
    "logdesc": logdesc_outputs,
}


def compute(groups: tuple[str, ...] = tuple(GROUPS)) -> dict[str, np.ndarray]:
    """Every recorded entry of ``groups``, computed now.

    One intra-op thread and full float32 matmul precision, whatever the caller's settings (a
    different thread count splits reductions differently), restored afterwards.
    """
    threads, precision = torch.get_num_threads(), torch.get_float32_matmul_precision()
    torch.set_num_threads(1)
    torch.set_float32_matmul_precision("highest")
    out: dict[str, np.ndarray] = {}
    try:
        for group in groups:
            for key, value in GROUPS[group]():
                if key in out:
                    raise KeyError(f"duplicate golden key {key}")
                out[key] = value
    finally:
        torch.set_num_threads(threads)
        torch.set_float32_matmul_precision(precision)
    return out


def fingerprint(value: np.ndarray) -> dict:
    """Shape, dtype, SHA-256 of the bytes and four fixed random projections of one array."""
    flat = np.ascontiguousarray(value).reshape(-1).astype(np.float64)
    weights = np.random.default_rng(0).standard_normal((4, flat.size))
    return {
        "shape": list(value.shape),
        "dtype": str(value.dtype),
        "sha256": hashlib.sha256(np.ascontiguousarray(value).tobytes()).hexdigest(),
        "projections": (weights @ np.nan_to_num(flat)).tolist(),
        "scale": float(np.abs(np.nan_to_num(flat)).sum()),
    }


def compare(recorded: dict[str, dict], now: dict[str, dict], *, exact: bool = True, rtol: float = 1e-4) -> list[str]:
    """Lines describing every difference between two recordings (empty: none).

    ``exact``: compare the SHA-256 (bit identity); else the projections, to ``rtol`` of the
    array's absolute sum (float32 entries) or ``rtol * 1e-5`` (float64).
    """
    problems = []
    for key in sorted(set(recorded) | set(now)):
        old, new = recorded.get(key), now.get(key)
        if new is None or old is None:
            problems.append(f"{key}: {'missing now' if new is None else 'new entry'}")
        elif old["shape"] != new["shape"] or old["dtype"] != new["dtype"]:
            problems.append(f"{key}: {old['shape']}/{old['dtype']} -> {new['shape']}/{new['dtype']}")
        elif exact:
            if old["sha256"] != new["sha256"]:
                diff = max(abs(a - b) for a, b in zip(old["projections"], new["projections"]))
                problems.append(f"{key}: not bit-identical (projection diff {diff:.3g})")
        else:
            tol = (rtol if old["dtype"] != "float64" else rtol * 1e-5) * max(old["scale"], 1e-30) + 1e-30
            diff = max(abs(a - b) for a, b in zip(old["projections"], new["projections"]))
            if diff > tol:
                problems.append(f"{key}: projection diff {diff:.3g} > {tol:.3g}")
    return problems


def fingerprints(groups: tuple[str, ...] = tuple(GROUPS)) -> dict[str, dict]:
    """:func:`fingerprint` of every entry of :func:`compute`."""
    return {key: fingerprint(value) for key, value in compute(groups).items()}


def load_recorded() -> tuple[dict[str, dict], dict[str, str]]:
    """The recorded fingerprints and the recording machine's :func:`machine_fingerprint`."""
    data = json.loads(OUTPUTS.read_text())
    return data["arrays"], data["machine"]


def main(argv: list[str]) -> int:
    if argv[:1] == ["record"]:
        arrays = fingerprints()
        OUTPUTS.write_text(json.dumps({"machine": machine_fingerprint(), "arrays": arrays}, indent=0) + "\n")
        print(f"recorded {len(arrays)} arrays to {OUTPUTS}")
        return 0
    if argv[:1] == ["check"]:
        recorded, _ = load_recorded()
        problems = compare(recorded, fingerprints())
        print("\n".join(problems) if problems else f"bit-identical: {len(recorded)} arrays")
        return 1 if problems else 0
    print("usage: golden_outputs.py record|check", file=sys.stderr)
    return 2


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))

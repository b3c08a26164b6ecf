"""Fixed-input outputs of the matcher and of every adapter, for checking that a refactor changes nothing.

``python tests/golden/golden_outputs.py record`` writes ``outputs.json`` beside this file: for each
array its shape, dtype, the SHA-256 of its bytes (bit identity) and four fixed random projections
(a float fingerprint). ``python tests/golden/golden_outputs.py check`` recomputes and lists every
array that is not bit-identical. ``tests/test_golden.py`` runs the check in the suite:
bit-identical where the recording machine's torch version and CPU capability match, the
projections within a float tolerance elsewhere (another BLAS kernel may round differently;
:func:`tolerances` says how the tolerance follows each array's scale). Inputs and weights are drawn
so that every CPU starts from the same bits (:func:`portable_parameters`, :func:`portable_randn`).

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


def portable_parameters(module: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """Overwrite ``module``'s parameters with draws that are the same bits on every CPU; returns it.

    PyTorch's initialisers are not: ``uniform_(a, b)`` and float32 ``randn`` run vectorised kernels
    chosen by ``ATEN_CPU_CAPABILITY`` (FMA or not, AVX2's float Box-Muller), so two machines start
    from weights that differ in the last bits, and a network amplifies that far beyond its own
    rounding. Each non-constant parameter gets ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))`` from numpy's
    generator (drawn in float64, then cast); constant ones (BatchNorm's ones and zeros, scalars such
    as ``log_sigma``) keep their value, which every machine sets alike.
    """
    rng = np.random.default_rng(seed)
    with torch.no_grad():
        for _, p in module.named_parameters():
            flat = p.detach().reshape(-1)
            if flat.numel() <= 1 or bool((flat == flat[0]).all()):
                continue
            fan_in = p[0].numel() if p.dim() > 1 else p.numel()
            bound = 1.0 / float(np.sqrt(fan_in))
            p.copy_(torch.from_numpy(rng.uniform(-bound, bound, tuple(p.shape))).to(p.dtype))
    return module


def portable_randn(*shape: int, generator: torch.Generator, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``torch.randn`` drawn in float64 (one scalar kernel on every CPU) and cast to ``dtype``.

    Float32 ``randn`` of 16 or more values runs a vectorised Box-Muller whose bits depend on the
    CPU capability; float64's does not.
    """
    return torch.randn(*shape, generator=generator, dtype=torch.float64).to(dtype)


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().copy()


def _cloud_pair(b: int, m: int, n: int, d: int, dtype: torch.dtype, seed: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    src = torch.rand(b, m, 3, generator=g, dtype=dtype)
    tgt = torch.rand(b, n, 3, generator=g, dtype=dtype)
    fs = portable_randn(b, m, d, generator=g, dtype=dtype)
    ft = portable_randn(b, n, d, generator=g, dtype=dtype)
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
                    matcher = portable_parameters(IMatcher(cfg).to(dtype)).train(mode == "train")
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
        portable_parameters(net)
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
    d = portable_randn(2, 40, 3, generator=g)
    pts = d / d.norm(dim=-1, keepdim=True) * torch.tensor([0.5, 0.3, 0.15])
    normals = pts / torch.tensor([0.5, 0.3, 0.15]) ** 2
    normals = normals / normals.norm(dim=-1, keepdim=True)
    _, _, _, _, gt = _cloud_pair(2, 4, 4, 3, torch.float32, seed=5)
    # Noise keeps the pairs' first-order compatibilities apart: on an exact copy they all equal 1,
    # the BatchNorm after the first compatibility layer divides by a near-zero variance, and its
    # gradients are then rounding noise amplified many times (different on every CPU).
    tgt = pts @ gt[:, :3, :3].transpose(1, 2) + gt[:, None, :3, 3] + 0.02 * portable_randn(2, 40, 3, generator=g)
    tgt_n = normals @ gt[:, :3, :3].transpose(1, 2)
    src6, tgt6 = torch.cat([pts, normals], -1), torch.cat([tgt, tgt_n], -1)
    for matcher in ("sinkhorn", "imatcher"):
        torch.manual_seed(0)
        net = RPMNet(feature_model=PPFNet(emb_dims=32, radius=0.5, num_neighbors=8))
        imatcher_rpmnet.patch(net, matcher, k=4, feature_dim=32)
        portable_parameters(net)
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
            portable_parameters(model)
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
            portable_parameters(model)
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


#: Groups whose arrays carry another precision than their dtype: LoGDesc takes float32 clouds and
#: frames, as upstream does, and runs its float64 layers on them.
WORKING_DTYPE = {"logdesc": "float32"}
#: Cross-machine tolerance, in units of the working dtype's machine epsilon (see :func:`compare`).
TOLERANCE_EPS = 1024.0


def _gradient_class(key: str) -> str | None:
    """The recording a gradient entry belongs to (``"<group>/.../train"``), or None for other entries."""
    return key.split("/grad/")[0] if "/grad/" in key else None


def tolerances(recorded: dict[str, dict], eps_units: float = TOLERANCE_EPS) -> dict[str, float]:
    """The cross-machine tolerance of every recorded float array's projections.

    A projection is a sum of the array's entries with standard normal weights, so its rounding is a
    multiple of the working dtype's epsilon times the scale of what was summed:

    * a value (an output, a buffer, the input gradients): ``eps_units * eps * scale``, ``scale``
      being the array's absolute sum;
    * a parameter gradient: the same, but with ``scale`` at least ``numel`` times the mean absolute
      entry of all gradients of the same recording. A gradient that is zero in exact arithmetic
      (a bias in front of a train-mode BatchNorm) is then rounding noise at the level of its
      neighbours, not of its own vanishing sum, and passes; any real gradient is held to its own scale.
    """
    sums: dict[str, list[float]] = {}
    for key, entry in recorded.items():
        cls = _gradient_class(key)
        if cls is not None:
            acc = sums.setdefault(cls, [0.0, 0.0])
            acc[0] += entry["scale"]
            acc[1] += float(np.prod(entry["shape"]))
    out = {}
    for key, entry in recorded.items():
        dtype = WORKING_DTYPE.get(key.split("/")[0], entry["dtype"])
        if dtype not in ("float16", "bfloat16", "float32", "float64"):
            continue
        eps = float(np.finfo(np.float32 if dtype in ("float16", "bfloat16") else dtype).eps)
        scale = entry["scale"]
        cls = _gradient_class(key)
        if cls is not None:
            total, count = sums[cls]
            scale = max(scale, float(np.prod(entry["shape"])) * total / max(count, 1.0))
        out[key] = eps_units * eps * max(scale, 1e-300)
    return out


def compare(recorded: dict[str, dict], now: dict[str, dict], *, exact: bool = True) -> list[str]:
    """Lines describing every difference between two recordings (empty: none).

    ``exact``: compare the SHA-256 (bit identity), the check where the recording machine's torch and
    CPU capability are this machine's. Else each float array's projections within
    :func:`tolerances`, and every other array (indices, masks) bit for bit.
    """
    problems = []
    tol = {} if exact else tolerances(recorded)
    for key in sorted(set(recorded) | set(now)):
        old, new = recorded.get(key), now.get(key)
        if new is None or old is None:
            problems.append(f"{key}: {'missing now' if new is None else 'new entry'}")
        elif old["shape"] != new["shape"] or old["dtype"] != new["dtype"]:
            problems.append(f"{key}: {old['shape']}/{old['dtype']} -> {new['shape']}/{new['dtype']}")
        elif old["sha256"] == new["sha256"]:
            continue
        else:
            diff = max(abs(a - b) for a, b in zip(old["projections"], new["projections"]))
            if key not in tol:
                problems.append(f"{key}: not bit-identical (projection diff {diff:.3g})")
            elif diff > tol[key]:
                problems.append(f"{key}: projection diff {diff:.3g} > {tol[key]:.3g}")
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

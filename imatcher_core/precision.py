"""Float32 matmul precision: geometry stays exact when the learned layers run in TF32 or bfloat16.

``torch.set_float32_matmul_precision("high" | "medium")`` (or the per-backend
``torch.backends.{cuda,mkldnn}.matmul.fp32_precision``) lets float32 matrix products round their
inputs: to TF32 on recent NVIDIA GPUs, to bfloat16 on CPUs with AMX/AVX512-BF16 (oneDNN). That is
the standard speed/precision trade for the learned layers, and iMatcher's follow it: h1's edge
GEMMs, the descriptor kNN and ``S_hat``. It is wrong for geometry. A squared distance written as
``|a|^2 + |b|^2 - 2 a.b`` loses everything to cancellation at bfloat16's 8-bit mantissa (for a
768-point object 0.2 m across and 0.8 m from the origin, under 10 % of the 3D nearest neighbours
agree with the exact ones), and a rotated point moves by up to ``2^-9`` of its distance to the
origin.

So every geometric product (distances, warps, Procrustes sums, transform algebra) goes through
:func:`exact_matmul`, which computes in float64 when the float32 setting is reduced for the
inputs' device and is a plain ``@`` otherwise (no cost in the default ``"highest"`` setting).
It also steps out of ``torch.autocast``, which would otherwise run those products in
float16/bfloat16.
"""

from __future__ import annotations

from contextlib import AbstractContextManager, nullcontext

import torch
from torch import Tensor

__all__ = ["autocast_enabled", "exact_cdist", "exact_matmul", "float32_matmul_is_reduced", "without_autocast"]


def _backend_precision(backend: object) -> str | None:
    matmul = getattr(backend, "matmul", None)
    value = getattr(matmul, "fp32_precision", None)
    return value if isinstance(value, str) else None


def float32_matmul_is_reduced(device: torch.device | str) -> bool:
    """Whether float32 matmuls on ``device`` may round their inputs below float32.

    * CUDA: TF32 (``torch.backends.cuda.matmul.fp32_precision == "tf32"``, which the legacy
      ``allow_tf32`` and ``set_float32_matmul_precision("high"/"medium")`` also set).
    * CPU: bfloat16 (``torch.backends.mkldnn.matmul.fp32_precision == "bf16"``, set by
      ``set_float32_matmul_precision("medium")``). oneDNN's ``"tf32"`` changes nothing on CPUs.
    * XPU (oneDNN): ``"bf16"`` or ``"tf32"``. Other devices: False.

    Older PyTorch without the per-backend attributes falls back to the legacy flags.
    """
    kind = torch.device(device).type
    if kind == "cuda":
        value = _backend_precision(torch.backends.cuda)
        if value is None:  # pragma: no cover - PyTorch < 2.9
            return bool(torch.backends.cuda.matmul.allow_tf32)
        return value == "tf32"
    if kind in ("cpu", "xpu"):
        value = _backend_precision(torch.backends.mkldnn)
        if value is None:  # pragma: no cover - PyTorch < 2.9
            return torch.get_float32_matmul_precision() == "medium"
        return value == "bf16" or (kind == "xpu" and value == "tf32")
    return False


def autocast_enabled(device: torch.device | str) -> bool:
    """Whether ``torch.autocast`` is active for ``device``'s type in the current thread."""
    kind = torch.device(device).type
    try:
        return bool(torch.is_autocast_enabled(kind))
    except TypeError:  # pragma: no cover - PyTorch < 2.4 has no device argument
        return bool(torch.is_autocast_cpu_enabled() if kind == "cpu" else torch.is_autocast_enabled())
    except RuntimeError:  # a device type autocast does not know ("meta"): it cannot be active there
        return False


def without_autocast(a: Tensor) -> AbstractContextManager[None]:
    """A context that disables ``torch.autocast`` for ``a``'s device type when it is active (else a no-op)."""
    kind = a.device.type
    return torch.autocast(kind, enabled=False) if autocast_enabled(kind) else nullcontext()


@torch.compiler.assume_constant_result
def _reduced_for(kind: str) -> bool:
    """:func:`float32_matmul_is_reduced` of a device type, a constant of a compiled graph.

    ``torch.compile`` cannot trace the backend-flag lookups; it calls this once while tracing and
    bakes the answer in (no guard): after changing the float32 matmul setting, ``torch._dynamo.reset()``
    recompiles with the new one.
    """
    return float32_matmul_is_reduced(kind)


def _needs_float64(a: Tensor) -> bool:
    return a.dtype == torch.float32 and _reduced_for(a.device.type)


def exact_matmul(a: Tensor, b: Tensor) -> Tensor:
    """``a @ b`` with full float32 products whatever the float32 matmul setting.

    Args:
        a: :math:`(..., n, k)`.
        b: :math:`(..., k, m)`, same dtype and device.

    Returns:
        :math:`(..., n, m)` in the inputs' dtype. Float32 inputs are multiplied in float64 (then
        rounded once) when the setting is reduced for their device; otherwise this is ``a @ b``.
        Never autocast.
    """
    with without_autocast(a):
        if _needs_float64(a):
            return (a.double() @ b.double()).to(a.dtype)
        return a @ b


def exact_cdist(a: Tensor, b: Tensor, origin: Tensor | None = None) -> Tensor:
    """``torch.cdist(a, b)`` (:math:`(B, M, 3), (B, N, 3) -> (B, M, N)`), exact far from the origin too.

    ``cdist`` uses the expansion ``|a|^2 + |b|^2 - 2 a.b`` (a matrix product) for large inputs,
    which cancels ``|a|^2 eps``: so both inputs are first expressed relative to one shared
    ``origin`` (:math:`(B, 3)`; default the mean of ``a``'s rows, detached; pass the masked
    centroid when ``a`` is padded), which changes no distance. Under a reduced float32 matmul
    setting the direct (subtract-square-sum) kernel is used instead.
    """
    if origin is None:
        origin = a.detach().mean(dim=1) if a.shape[1] else a.new_zeros(a.shape[0], a.shape[-1])
    shift = origin.detach().to(a.dtype)[:, None]
    a, b = a - shift, b - shift
    with without_autocast(a):
        if _needs_float64(a):
            return torch.cdist(a, b, compute_mode="donot_use_mm_for_euclid_dist")
        return torch.cdist(a, b)

"""h1's inference path: the EdgeConv edges a few neighbour ranks at a time, in place, no autograd.

The chunked evaluation of the GCNN's edge layers (paper Sec. 4.1, Eqs. (3)-(4) and h1):
:func:`forward_streaming` computes the same function as :func:`.edgeconv.forward_full` (every edge
map whole, for autograd) in fewer memory passes and with one edge map in memory instead of three.
Its kernels are :mod:`.edgeconv`'s; :func:`.fused.local_consistency` chooses between the two.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from .edgeconv import (
    EdgeGraph,
    add_relu,
    affine_from_sums,
    affine_relu,
    batched_linear_channels_first,
    channel_major_linear,
    channel_moments,
    edge_sum,
    gamma_sign,
    pool_and_project,
    scale_out_offset,
    sum_of_squares,
)
from .reference import EdgeConvWeights

__all__ = ["STREAM_COLUMNS", "forward_streaming"]

#: Edges per batch item that the inference path keeps in flight per chunk (see
#: :func:`forward_streaming`); about 3 MB of layer-2 activations at d = 256 (4 neighbour ranks
#: at M = 768, the fastest of 1-12 ranks on a 2-core AVX-512 CPU).
STREAM_COLUMNS = 3072


@dataclass
class _Stream:
    """The layout of one streamed batch: its chunks of neighbour ranks and the buffers they share."""

    b: int  # batch items
    m: int  # points per item
    d: int  # channels of layer 1's rows
    channel_major: bool  # maps as (C, B, E) memory behind (B, C, E) views (one GEMM over the batch)
    linear: Callable[..., Tensor]  # the edge GEMM for that layout
    chunks: list[slice]  # consecutive neighbour ranks
    widths: list[int]  # edges of each chunk, whole batch
    scratch: Tensor  # flat, one chunk's (B r M, d) gathers, then its (B, 2d, r M) layer-3 output

    def edge_map(self, memory: Tensor, channels: int) -> Tensor:
        """A ``(B, channels, E)`` view of flat ``memory``, batch- or channel-major."""
        if self.channel_major:
            return memory.view(channels, self.b, -1).transpose(0, 1)
        return memory.view(self.b, channels, -1)


def forward_streaming(block: EdgeConvWeights, graph: EdgeGraph, table: Tensor, point_shift: Tensor) -> Tensor:
    """Inference: layers 1 and 3 a chunk of neighbour ranks at a time, in place, no autograd (less memory traffic).

    Two allocations carry every edge map: layer 2's output (the one whole map, chunk after chunk in
    one block) and one chunk-sized scratch buffer, reused from chunk to chunk: it holds the gathered
    layer-1 rows while layer 2 runs and layer 3's outputs after (a first chunk of a single neighbour
    rank writes its layer-3 output into the running max's own ``(B, 2d, M)`` buffer instead).
    Padded edges: zeroed before each GEMM; kept out of the max only where a real point has them
    (``EdgeGraph.max_blocked``), since a padded point pools to 0 whatever its edges hold.

    The same function as :func:`.edgeconv.forward_full`, in fewer memory passes: layer 2 runs with
    ``sign(gamma_2)`` folded into its weight rows, so that its GroupNorm scale ``s`` is positive and
    ``ReLU(s y + t) = s ReLU(y + t / s)``: ``s`` goes into layer 3's weight columns
    (:func:`.edgeconv.scale_out_offset`) where those per-item weights are small next to the edge map.

    Layout: batch-major ``(B, C, E)`` maps and one GEMM per item by default. Many small items
    whose weights stay shared (B > 1 without the fold, e.g. GeoTransformer's patches) keep their
    maps channel-major, ``(C, B, E)`` memory behind the same ``(B, C, E)`` views, so that every
    edge GEMM is one ``(C_out, C_in) x (C_in, B E)`` product (:func:`.edgeconv.channel_major_linear`);
    the statistics and the max read the same contiguous rows either way.

    Args:
        block: the h1 parameters.
        graph: the kNN graph.
        table: :math:`(B M, d)` layer 1's neighbour rows (:func:`.edgeconv.first_layer_affine`).
        point_shift: :math:`(B, M, d)` layer 1's per-point shifts.

    Returns:
        :math:`(B, M, d)`, as :func:`.edgeconv.pool_and_project`.
    """
    b, m, d = point_shift.shape
    k = graph.idx.shape[1]
    # The fold needs per-item layer-3 weights; without it the weights are shared across the batch.
    may_fold = 8 * d <= k * m
    channel_major = b > 1 and not may_fold
    chunks = graph.rank_chunks(STREAM_COLUMNS)
    widths = [b * (r.stop - r.start) * m for r in chunks]
    stream = _Stream(
        b, m, d, channel_major, channel_major_linear if channel_major else batched_linear_channels_first, chunks,
        widths, point_shift.new_empty(2 * d * max(widths)),
    )  # fmt: skip
    layer2 = [stream.edge_map(y, d) for y in point_shift.new_empty(d * sum(widths)).split([d * w for w in widths])]
    scale2, shift2 = _layer2(block, graph, stream, table, point_shift, layer2)

    # The fold costs per-item weights, (B, 2d, d): worth it only when they are small next to
    # the (B, d, k M) map whose multiply pass they save (not for GeoTransformer's small patches).
    # The check reads two flags on the host: free on the CPU (where the fold pays), a sync elsewhere.
    offset2 = scale_out_offset(scale2, shift2) if may_fold and scale2.device.type == "cpu" else None
    y_max, sum_x, sum_sq = _layer3_pooled(block, graph, stream, layer2, scale2, shift2, offset2, point_shift)
    if offset2 is not None:
        sum_x = sum_x * scale2
    return pool_and_project(block, graph, y_max, sum_x, sum_sq)


def _layer2(
    block: EdgeConvWeights, graph: EdgeGraph, stream: _Stream, table: Tensor, point_shift: Tensor,
    layer2: list[Tensor],
) -> tuple[Tensor, Tensor]:
    """Layers 1 and 2, chunk by chunk, into ``layer2``; its statistics need every edge (the one whole map).

    Layer 2 runs with ``sign2 = sign(gamma_2)`` folded into its weight rows.

    Returns:
        ``scale2, shift2`` :math:`(B, d)`, ``scale2 = |s|``: ``GroupNorm(y + b2) = scale2 * (sign2 * y) + shift2``.
    """
    b, d = stream.b, stream.d
    shift_rows = point_shift[:, None]  # (B, 1, M, d)
    zero_padded_rows = not graph.all_valid and graph.max_blocked is None
    if zero_padded_rows:  # only padded points have padded edges: ReLU(-inf - table_j) = 0 zeroes their rows
        shift_rows = shift_rows.masked_fill(graph.lonely[..., None], -math.inf)
    sign2 = gamma_sign(block.norm2)  # (d,)
    weight2 = block.edge2.weight * sign2[:, None]
    sum2 = sq2 = table.new_zeros(b, d)
    for ranks, width, y in zip(stream.chunks, stream.widths, layer2, strict=True):
        x = graph.gather_rows(table, ranks, out=stream.scratch[: d * width].view(-1, d))  # (B, r, M, d)
        x = add_relu(shift_rows, x, alpha=-1.0, out=x)  # ReLU(point_shift_i - table_j)
        if not graph.all_valid and not zero_padded_rows:
            x.mul_(graph.weight[:, ranks, :, None])
        stream.linear(weight2, x.view(b, -1, d).transpose(1, 2), out=y)  # sign2 * W2 x
        s1, s2 = channel_moments(y)  # (B, d) each
        sum2, sq2 = sum2 + s1, sq2 + s2
    scale2, shift2 = affine_from_sums(sum2 * sign2, sq2, graph.count, block.norm2, block.edge2.bias)
    return scale2 * sign2, shift2


def _layer3_pooled(
    block: EdgeConvWeights, graph: EdgeGraph, stream: _Stream, layer2: list[Tensor], scale2: Tensor,
    shift2: Tensor, offset2: Tensor | None, point_shift: Tensor,
) -> tuple[Tensor, Tensor, Tensor]:
    """Layer 3, chunk by chunk: its ``(B, 2d, r M)`` output is reduced (squares, max) and dropped.

    ``offset2`` not None: layer 3's input is ``scale2 * ReLU(y + offset2)`` and ``scale2`` goes into
    W3 (the caller scales ``sum_x`` back).

    Returns:
        ``y_max`` :math:`(B, 2d, M)`, ``sum_x`` :math:`(B, d)`, ``sum_sq`` :math:`(B, 2d)`, as
        :func:`.edgeconv.pool_and_project` takes them.
    """
    b, m, d = stream.b, stream.m, stream.d
    weight3 = block.edge3.weight * gamma_sign(block.norm3)[:, None]  # (2d, d)
    if offset2 is not None:
        weight3 = weight3 * scale2[:, None, :]  # (B, 2d, d)
    sum_x = point_shift.new_zeros(b, d)  # as table.new_zeros: the same dtype and device
    sum_sq = point_shift.new_zeros(b, 2 * d)
    y_max: Tensor | None = None
    for ranks, width, y2 in zip(stream.chunks, stream.widths, layer2, strict=True):
        if offset2 is None:
            affine_relu(y2, scale2[..., None], shift2[..., None])
        else:
            add_relu(y2, offset2[..., None], out=y2)
        x = y2.view(b, d, -1, m)
        if not graph.all_valid:
            x.mul_(graph.weight[:, None, ranks])
        x = x.flatten(2)
        sum_x += edge_sum(x)
        # A first chunk of one rank writes straight into the running max's own memory (no copy).
        single = y_max is None and ranks.stop - ranks.start == 1
        memory = point_shift.new_empty(2 * d * b * m) if single else stream.scratch[: 2 * d * width]
        y = stream.linear(weight3, x, out=stream.edge_map(memory, 2 * d)).view(b, 2 * d, -1, m)
        sum_sq += sum_of_squares(y)
        if graph.max_blocked is not None:  # the chunk buffer is scratch: block padded edges in place
            y.masked_fill_(graph.max_blocked[:, None, ranks], -math.inf)
        ranks_left = range(y.shape[2])
        if y_max is None:  # the first chunk starts the running max from its first two ranks (no copy, no fill)
            y_max = torch.maximum(y[:, :, 0], y[:, :, 1]) if y.shape[2] > 1 else y[:, :, 0]
            ranks_left = range(2, y.shape[2])
        for rank in ranks_left:  # running max, one (B, 2d, M) slice at a time (amax fills, then reduces)
            torch.maximum(y_max, y[:, :, rank], out=y_max)
    assert y_max is not None  # at least one chunk
    return y_max, sum_x, sum_sq

"""Stand-in for ``geotransformer/utils/data.py`` (own code, upstream's signatures and stacked-mode contract).

``registration_collate_fn_stack_mode(data_dicts, num_stages, voxel_size, search_radius, neighbor_limits,
precompute_data=True)`` concatenates ``[ref_1..ref_B, src_1..src_B]`` and, per stage, grid-subsamples
(voxel doubling each stage), then gives ``neighbors`` / ``subsampling`` / ``upsampling`` index tables padded
with the support size and cut to the stage's neighbour limit **by a column slice** (non-contiguous, as
upstream's ``radius_search`` returns them). ``calibrate_neighbors_stack_mode`` histograms the neighbourhood
sizes until ``sample_threshold`` neighbourhoods were seen and keeps ``keep_ratio`` of them per stage.
"""

import numpy as np
import torch


def _grid_subsample(points, voxel_size):
    keys = torch.floor(points / voxel_size).long()
    _, inverse = torch.unique(keys, dim=0, return_inverse=True)
    sums = torch.zeros(int(inverse.max()) + 1, 3, dtype=points.dtype).index_add_(0, inverse, points)
    counts = torch.bincount(inverse).to(points.dtype)[:, None]
    return sums / counts


def _radius_table(queries, supports, q_lengths, s_lengths, radius, limit):
    """(Q, W) indices of the supports within ``radius`` of each query (same batch element), padded with S."""
    rows = []
    q0 = s0 = 0
    width = 1
    for nq, ns in zip(q_lengths.tolist(), s_lengths.tolist()):
        d = torch.cdist(queries[q0:q0 + nq], supports[s0:s0 + ns])
        for r in range(nq):
            idx = torch.nonzero(d[r] <= radius).flatten()
            idx = idx[d[r, idx].argsort()] + s0
            rows.append(idx)
            width = max(width, idx.numel())
        q0, s0 = q0 + nq, s0 + ns
    table = torch.full((len(rows), width), supports.shape[0], dtype=torch.long)
    for r, idx in enumerate(rows):
        table[r, :idx.numel()] = idx
    return table[:, :limit] if limit > 0 else table


def precompute_data_stack_mode(points, lengths, num_stages, voxel_size, radius, neighbor_limits):
    assert num_stages == len(neighbor_limits)
    points_list, lengths_list = [points], [lengths]
    size = voxel_size
    for _ in range(1, num_stages):
        size *= 2
        parts, start = [], 0
        for n in lengths_list[-1].tolist():
            parts.append(_grid_subsample(points_list[-1][start:start + n], size))
            start += n
        points_list.append(torch.cat(parts))
        lengths_list.append(torch.tensor([p.shape[0] for p in parts], dtype=torch.long))
    neighbors, subsampling, upsampling = [], [], []
    r = radius
    for i in range(num_stages):
        neighbors.append(_radius_table(points_list[i], points_list[i], lengths_list[i], lengths_list[i], r,
                                       int(neighbor_limits[i])))
        if i < num_stages - 1:
            subsampling.append(_radius_table(points_list[i + 1], points_list[i], lengths_list[i + 1],
                                             lengths_list[i], r, int(neighbor_limits[i])))
            upsampling.append(_radius_table(points_list[i], points_list[i + 1], lengths_list[i],
                                            lengths_list[i + 1], 2 * r, int(neighbor_limits[i + 1])))
        r *= 2
    return {"points": points_list, "lengths": lengths_list, "neighbors": neighbors, "subsampling": subsampling,
            "upsampling": upsampling}


def registration_collate_fn_stack_mode(data_dicts, num_stages, voxel_size, search_radius, neighbor_limits,
                                       precompute_data=True):
    batch_size = len(data_dicts)
    collated = {}
    for data_dict in data_dicts:
        for key, value in data_dict.items():
            if isinstance(value, np.ndarray):
                value = torch.from_numpy(value)
            collated.setdefault(key, []).append(value)
    feats = torch.cat(collated.pop("ref_feats") + collated.pop("src_feats"), dim=0)
    clouds = collated.pop("ref_points") + collated.pop("src_points")
    lengths = torch.LongTensor([c.shape[0] for c in clouds])
    points = torch.cat(clouds, dim=0)
    if batch_size == 1:
        collated = {k: v[0] for k, v in collated.items()}
    collated["features"] = feats
    if precompute_data:
        collated.update(precompute_data_stack_mode(points, lengths, num_stages, voxel_size, search_radius,
                                                   neighbor_limits))
    else:
        collated["points"], collated["lengths"] = points, lengths
    collated["batch_size"] = batch_size
    return collated


def calibrate_neighbors_stack_mode(dataset, collate_fn, num_stages, voxel_size, search_radius, keep_ratio=0.8,
                                   sample_threshold=2000):
    bound = int(np.ceil(4 / 3 * np.pi * (search_radius / voxel_size + 1) ** 3))
    hists = np.zeros((num_stages, bound), dtype=np.int64)
    for i in range(len(dataset)):
        data = collate_fn([dataset[i]], num_stages, voxel_size, search_radius, [bound] * num_stages,
                          precompute_data=True)
        for s, table in enumerate(data["neighbors"]):
            counts = (table < table.shape[0]).sum(1).numpy()
            hists[s] += np.bincount(counts, minlength=bound)[:bound]
        if hists.sum(1).min() > sample_threshold:
            break
    cum = np.cumsum(hists, axis=1)
    return (cum < keep_ratio * cum[:, -1:]).sum(1)

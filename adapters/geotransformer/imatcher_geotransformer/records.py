"""The last forward of the trainer protocol's ``estimate``, and the kit's match record of it.

:func:`~.training.estimate` runs one GeoTransformer forward per pair (upstream's batch size is 1) and keeps each
pair's ``(data_dict, output_dict)`` on the model (:func:`remember_outputs`, :func:`last_outputs`). The patch's
``records`` hook (:func:`correspondence_records`, on :data:`~.adapter.ADAPTER`) turns them into the kit's
:class:`~imatcher_core.plugin.CorrespondenceRecord`, so that ``last_match``, ``inlier_ratio`` and
``set_ground_truth`` are the kit's :class:`~imatcher_core.plugin.Adapter` methods, as for every adapter.

What differs from the score-matrix adapters, and why:

* The record is a :class:`~imatcher_core.plugin.CorrespondenceRecord`, not a ``MatchRecord``: this model's last
  match is, per pair, the dense correspondences its local-to-global registration keeps (``ref_corr_points`` /
  ``src_corr_points`` / ``corr_scores``, gathered from many patch pairs' ``(K+1, K+1)`` matrices), not one
  score matrix over the clouds; its IR is the share of those within the radius, and it trains with its own
  ``L_oc + L_m``, not the gap loss.
* ``Adapter(gt_as_given=True)``: the model builds its GT superpoint pairs, ``L_oc`` and ``L_m`` from
  ``data_dict["transform"]``, so the GT goes in exactly as the dataset gives it (checked rigid, but a
  near-rotation of published poses is not replaced by the nearest exact one), as upstream feeds it.
* An upstream experiment augments its training pairs inside its forward (the GT follows, in its
  ``data_dict``): the record then carries those GTs (``own_gt``), and the IR is judged against them.
"""

from __future__ import annotations

from typing import Any

from torch import nn

from imatcher_core.plugin import CorrespondenceRecord, PatchRecord, unwrap_parallel

from .upstream import upstream_state

__all__ = ["correspondence_records", "last_outputs", "remember_outputs"]

_LAST = "_imatcher_scene_last"


def remember_outputs(net: nn.Module, outputs: list[tuple[dict[str, Any], dict[str, Any]]]) -> None:
    """Keep ``(data_dict, output_dict)`` of each pair of a forward pass on the (unwrapped) model."""
    setattr(unwrap_parallel(net), _LAST, outputs)


def last_outputs(net: nn.Module) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """``(data_dict, output_dict)`` of each pair of the last :func:`~.training.estimate`.

    Raises:
        RuntimeError: no forward recorded yet.
    """
    outs = getattr(unwrap_parallel(net), _LAST, None)
    if outs is None:
        raise RuntimeError("imatcher_geotransformer: no forward recorded; call estimate() first")
    return outs


def correspondence_records(root: nn.Module, record: PatchRecord) -> list[CorrespondenceRecord]:
    """The patch's ``records`` hook: one :class:`~imatcher_core.plugin.CorrespondenceRecord` of the last forward.

    Per pair: ``ref_corr_points`` (the target end, :math:`(C, 3)`), ``src_corr_points`` (:math:`(C, 3)`) and
    ``corr_scores`` (:math:`(C,)`); for an upstream experiment also its ``data_dict["transform"]`` (the GT of
    the clouds as its forward saw them, augmented in training).
    """
    outs = last_outputs(root)
    own_gt = [data["transform"] for data, _ in outs] if upstream_state(root) is not None else None
    return [CorrespondenceRecord(matcher=record.options["matcher"], tgt_xyz=[o["ref_corr_points"] for _, o in outs],
                                 src_xyz=[o["src_corr_points"] for _, o in outs],
                                 scores=[o["corr_scores"] for _, o in outs], own_gt=own_gt)]  # fmt: skip

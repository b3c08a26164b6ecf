"""One adapter description, and the public API every adapter gets from it.

An adapter module defines only its seam (what models it supports, the patched methods, its
options) in an :class:`Adapter` and binds the generic functions::

    ADAPTER = Adapter(tag="dcp", matchers=MATCHERS, detect=detect, options=_options, build=_build)
    unpatch, is_patched, patched = ADAPTER.unpatch, ADAPTER.is_patched, ADAPTER.patched

so that every adapter behaves the same way:

* ``DataParallel`` / ``DistributedDataParallel`` wrappers are unwrapped by every function;
* ``patch`` with the options the model is already patched with is a no-op; other options replace
  the patch (fresh iMatcher weights unless an ``imatcher`` module is given), with one
  :class:`~.patching.RepatchWarning` naming what changed when matcher parameters were replaced (an
  optimizer created before holds the old ones: create it again; ``unpatch`` first to re-patch quietly);
* ``patch`` / ``unpatch`` of a model patched by *another* adapter raise the same ValueError,
  naming that adapter; ``unpatch`` of an unpatched model is a no-op;
* ``patched()`` puts the previous state back on exit: the previous patch of this adapter (the
  very classes and iMatcher modules, so trained weights included, with its options), or no patch.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor, nn

from .._checks import check_rigid_transform
from .correspondence_record import CorrespondenceRecord, record_correspondence_inlier_ratio
from .kit import check_choice
from .layer import MatchingLayer, MatchRecord, layer_records, record_gap_loss, record_inlier_ratio
from .patching import (
    PatchRecord,
    apply_patch,
    get_patch,
    matcher_parameters,
    remove_patch,
    resume_patch,
    suspend_patch,
    unwrap_parallel,
    warn_repatch,
)
from .provenance import install_weights_guard

__all__ = ["Adapter", "PatchPlan", "Target"]

#: One module to patch: (the module, the attributes of its per-instance class, the children to add).
Target = tuple[nn.Module, Mapping[str, Any], Mapping[str, nn.Module]]


@dataclass
class PatchPlan:
    """What an adapter's ``build`` returns: the modules to patch and the record's initial state."""

    targets: list[Target]
    state: dict[str, Any] = field(default_factory=dict)  # copied into PatchRecord.state


@dataclass(frozen=True, eq=False)
class Adapter:
    """An adapter's seam; its methods are the adapter's public patch API.

    Attributes:
        tag: the adapter's short name (``"dcp"``); the package is ``imatcher_<tag>``.
        matchers: the valid ``matcher`` values.
        detect: ``detect(root)`` raises (TypeError / ValueError) when the unwrapped model is not
            supported; its return value is ignored here.
        options: ``options(root, matcher, **options) -> dict``: validates the adapter's options and
            returns them normalised (what the patch record keeps and compares); without ``matcher``.
            ``root`` is None when the options are checked before any model exists
            (:func:`~imatcher_core.plugin.construction.patch_on_construction`).
        build: ``build(root, options, imatcher) -> PatchPlan`` with ``options`` including
            ``"matcher"`` and ``imatcher`` the module given to :meth:`patch` (or None).
        on_unpatch: ``on_unpatch(root, record)``, adapter clean-up after its patch is removed.
        main_record: which record of a forward pass :meth:`last_match` returns (DCP: 0, the
            source-onto-target call; RPMNet: -1, the last iteration).
        construction_targets: the model classes ``imatcher run`` patches as they are built, as
            ``"module:QualName"`` (``"learning3d.models.dcp:DCP"``); their subclasses are patched too
            (:mod:`imatcher_core.plugin.construction`).
        matcher_options: its options named like :class:`~imatcher_core.matcher.IMatcherConfig` fields
            (``k``, ``feature_dim``, ...) configure the iMatcher it builds, so ``imatcher run`` checks their
            values before the script runs (an iMatcher is built from them on the meta device).
        records: ``records(root, record) -> list[MatchRecord]``, for a patch whose matching step is not a
            :class:`MatchingLayer` call (the baseline's own transport): the last forward's records, built from
            the patch record's state (:meth:`MatchRecord.of_scores`). Without it the patch's ``"layer"`` has
            them. Either way :meth:`last_matches`, :meth:`last_match`, :meth:`inlier_ratio` and
            :meth:`set_ground_truth` (without a layer: into ``record.state["gt"]``) are this class's. A model
            whose matching ends in dense correspondences returns a
            :class:`~.correspondence_record.CorrespondenceRecord` per forward instead (its IR is then
            :func:`~.correspondence_record.record_correspondence_inlier_ratio`; it trains with its own loss).
        gt_as_given: :meth:`set_ground_truth` and :meth:`inlier_ratio` keep the GT exactly as given (still
            checked rigid, but a near-rotation is not projected onto an exact one), for a model whose own
            pipeline consumes the GT (its GT correspondences and loss come from it), so that its numbers are
            those of the baseline fed the same poses. Default False: near-rotations are made exact.
    """

    tag: str
    matchers: tuple[str, ...]
    detect: Callable[[nn.Module], Any]
    options: Callable[..., dict[str, Any]]
    build: Callable[[nn.Module, dict[str, Any], nn.Module | None], PatchPlan]
    on_unpatch: Callable[[nn.Module, PatchRecord], None] | None = None
    main_record: int = -1
    construction_targets: tuple[str, ...] = ()
    matcher_options: bool = False
    records: Callable[[nn.Module, PatchRecord], list[MatchRecord] | list[CorrespondenceRecord]] | None = None
    gt_as_given: bool = False

    @property
    def name(self) -> str:
        """The adapter's package name, ``imatcher_<tag>``."""
        return f"imatcher_{self.tag}"

    def record(self, model: nn.Module) -> PatchRecord | None:
        """This adapter's patch record of ``model`` (unwrapped), None when it is not patched.

        Raises:
            ValueError: ``model`` is patched by another adapter.
        """
        record = get_patch(unwrap_parallel(model))
        if record is not None and record.tag != self.tag:
            raise ValueError(f"the model is patched by imatcher_{record.tag}, not {self.name}")
        return record

    def is_patched(self, model: nn.Module) -> bool:
        """True when this adapter has patched ``model`` (or the module a parallel wrapper holds)."""
        record = get_patch(unwrap_parallel(model))
        return record is not None and record.tag == self.tag

    def normalised_options(self, model: nn.Module, matcher: str, options: Mapping[str, Any]) -> dict[str, Any]:
        """Check that this adapter supports ``model`` and validate ``matcher`` and ``options``.

        Returns:
            The options as the patch record keeps them: ``{"matcher": matcher, ...}``.
        """
        root = unwrap_parallel(model)
        self.detect(root)
        check_choice("matcher", matcher, self.matchers, f" for {self.name}")
        return {"matcher": matcher, **self.options(root, matcher, **options)}

    def patch(self, model: nn.Module, matcher: str = "imatcher", *, imatcher: nn.Module | None = None,
              allow_untrained: bool = False, **options: Any) -> nn.Module:
        """Patch ``model`` in place (see the module docstring for the rules).

        Args:
            model: the model, or a ``DataParallel`` / ``DistributedDataParallel`` holding it.
            matcher: one of :attr:`matchers`.
            imatcher: an existing (e.g. trained) matcher module for ``build`` to use.
            allow_untrained: evaluate the matcher even when a checkpoint without its weights was
                loaded into the model (:mod:`imatcher_core.plugin.provenance`; default: that raises).
            **options: the adapter's options.

        Returns:
            ``model``.

        Under ``torch.inference_mode()`` the new matcher is still built with ordinary tensors (its
        construction runs under ``inference_mode(False)``), so the model can be trained afterwards.

        Raises:
            ValueError: the model is patched by another adapter, or an invalid option.
        """
        root = unwrap_parallel(model)
        record = self.record(root)
        wanted = self.normalised_options(root, matcher, options)
        old = None
        if record is not None:
            if record.options == wanted and imatcher is None:
                record.state["allow_untrained"] = bool(allow_untrained)
                return model
            old = (record, matcher_parameters(record))
            self._remove(root, record)
        with torch.inference_mode(False):  # inference-mode parameters could never be trained
            plan = self.build(root, wanted, imatcher)
        record = apply_patch(root, self.tag, wanted, plan.targets)
        record.state.update(plan.state)
        install_weights_guard(record, allowed=allow_untrained)
        if imatcher is not None:
            record.state["weights"] = "given"
        if old is not None:
            warn_repatch(root, old[0], old[1], record)
        return model

    def _remove(self, root: nn.Module, record: PatchRecord) -> None:
        remove_patch(root)
        if self.on_unpatch is not None:
            self.on_unpatch(root, record)

    def unpatch(self, model: nn.Module) -> nn.Module:
        """Remove this adapter's patch from ``model``: the original classes back, its children removed.

        A no-op on an unpatched model.

        Returns:
            ``model``.

        Raises:
            ValueError: the model is patched by another adapter.
        """
        root = unwrap_parallel(model)
        record = self.record(root)
        if record is not None:
            self._remove(root, record)
        return model

    def patched(self, model: nn.Module, matcher: str = "imatcher", **options: Any
                ) -> AbstractContextManager[nn.Module]:
        """Context manager: ``model`` patched with ``matcher`` and ``options`` inside, its previous state after.

        A model patched with the same options is used as it is; a previous patch with other
        options is suspended and put back on exit (same iMatcher modules and options); an
        unpatched model is unpatched on exit.
        """
        return self._patched(model, matcher, options)

    @contextmanager
    def _patched(self, model: nn.Module, matcher: str, options: dict[str, Any]) -> Iterator[nn.Module]:
        root = unwrap_parallel(model)
        record = self.record(root)
        if record is not None and "imatcher" not in options:
            if record.options == self.normalised_options(root, matcher, options):
                yield model
                return
        suspended = suspend_patch(root) if record is not None else None
        try:
            self.patch(model, matcher, **options)
            try:
                yield model
            finally:
                self.unpatch(model)
        finally:
            if suspended is not None:
                resume_patch(root, suspended)

    def without_patch(self, model: nn.Module) -> AbstractContextManager[nn.Module]:
        """Context manager: ``model`` without this adapter's patch inside, the same patch back after."""
        return self._without_patch(model)

    @contextmanager
    def _without_patch(self, model: nn.Module) -> Iterator[nn.Module]:
        root = unwrap_parallel(model)
        suspended = suspend_patch(root) if self.record(root) is not None else None
        try:
            yield model
        finally:
            if suspended is not None:
                resume_patch(root, suspended)

    # The match records: a MatchingLayer's (``state["layer"]``, PatchPlan's state), or the ``records`` hook's.

    def _patch_record(self, model: nn.Module) -> PatchRecord:
        record = self.record(model)
        if record is None or ("layer" not in record.state and self.records is None):
            raise ValueError(f"the model is not patched by {self.name} (call {self.name}.patch(net) first)")
        return record

    def layer(self, model: nn.Module) -> MatchingLayer:
        """The :class:`MatchingLayer` this adapter put on ``model``.

        Raises:
            ValueError: ``model`` is not patched by this adapter.
        """
        record = self.record(model)
        if record is None or "layer" not in record.state:
            raise ValueError(f"the model is not patched by {self.name} (call {self.name}.patch(net) first)")
        return record.state["layer"]

    def _checked_gt(self, gt_transform: Tensor, name: str = "gt_transform") -> Tensor:
        """``gt_transform`` checked rigid; near-rotations made exact unless :attr:`gt_as_given`."""
        return check_rigid_transform(gt_transform, name, project=not self.gt_as_given)

    def last_matches(self, model: nn.Module) -> list[MatchRecord] | list[CorrespondenceRecord]:
        """The records of the last forward pass (a new list).

        Raises:
            ValueError: not patched by this adapter, or no forward pass yet.
        """
        record = self._patch_record(model)
        if "layer" in record.state:
            return list(layer_records(record.state["layer"]))
        return list(self.records(unwrap_parallel(model), record))  # type: ignore[misc]

    def set_ground_truth(self, model: nn.Module, gt_transform: Tensor | None) -> None:
        """Give the matching layer the (detached) GT ``(B, 4, 4)`` of the next forward passes, or None.

        Raises:
            ValueError: ``gt_transform`` is not a float ``(B, 4, 4)`` rigid transform (zeros, a scaled
                or random matrix, a reflection, a bad last row, an integer tensor, NaN).
        """
        record = self._patch_record(model)
        if gt_transform is not None:
            gt_transform = self._checked_gt(gt_transform).detach()
        if "layer" in record.state:
            record.state["layer"].gt_transform = gt_transform
        else:
            record.state["gt"] = gt_transform

    def last_match(self, model: nn.Module) -> MatchRecord | CorrespondenceRecord:
        """The main matching record of the last forward pass (see :attr:`main_record`).

        Returns:
            A :class:`MatchRecord`: ``log_scores_with_dustbin`` (B, M+1, N+1), ``src_xyz`` (B, M, 3),
            ``tgt_xyz`` (B, N, 3), masks, ``src_to_input`` (B, 4, 4); or, from a ``records`` hook of dense
            correspondences, a :class:`~.correspondence_record.CorrespondenceRecord` (per pair ``(C_b, 3)``).
        """
        return self.last_matches(model)[self.main_record]

    def training_loss(self, model: nn.Module, gt_transform: Tensor, threshold: float, margin: float = 0.5) -> Tensor:
        """MDGAT's gap loss of the last forward pass's records, their mean, without re-running the model.

        The trainer protocol's ``training_loss`` (:mod:`.trainer`) for an adapter whose every matching step is a
        :class:`MatchingLayer` call; each record's dustbin is the patch's (:func:`~.record.record_gap_loss`).

        Args:
            model: the patched model, after a forward pass.
            gt_transform: :math:`(B, 4, 4)` source -> target.
            threshold: GT match radius (units of the points).
            margin: the gap.

        Returns:
            Scalar loss.

        Raises:
            ValueError: ``gt_transform`` is not a float ``(B, 4, 4)`` rigid transform, or no forward pass yet.
        """
        gt_transform = check_rigid_transform(gt_transform, "gt_transform")
        records = self.last_matches(model)
        if not records:
            raise ValueError(f"no forward pass of the model patched by {self.name} since it was patched")
        if isinstance(records[0], CorrespondenceRecord):
            raise TypeError(f"{self.name} records dense correspondences, which have no gap loss: use its own "
                            "training_loss")  # fmt: skip
        return torch.stack([record_gap_loss(r, gt_transform, threshold, margin) for r in records]).mean()

    def inlier_ratio(self, model: nn.Module, gt_transform: Tensor, threshold: float) -> Tensor:
        """:math:`(B,)` share of :meth:`last_match`'s mutual top-1 pairs within ``threshold`` under the GT.

        For a :class:`~.correspondence_record.CorrespondenceRecord`: the share of its correspondences
        (:func:`~.correspondence_record.record_correspondence_inlier_ratio`, float64 on the CPU).

        Raises:
            ValueError: ``gt_transform`` is not a float ``(B, 4, 4)`` rigid transform.
        """
        gt_transform = self._checked_gt(gt_transform)
        record = self.last_match(model)
        if isinstance(record, CorrespondenceRecord):
            return record_correspondence_inlier_ratio(record, gt_transform, threshold)
        return record_inlier_ratio(record, gt_transform, threshold)

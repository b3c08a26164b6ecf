"""What a run's data is: :class:`DataOptions` (how pairs are drawn), the ``--data`` spec, :class:`DataBundle`."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

from torch.utils.data import Dataset

__all__ = ["KINDS", "DataBundle", "DataOptions", "parse_data_spec"]

KINDS = ("tudl", "mvp", "synthetic-tudl", "synthetic-mvp", "3dmatch", "kitti", "synthetic-3dmatch", "synthetic-kitti")


@dataclass
class DataOptions:
    """How pairs are drawn from a dataset (defaults: the paper's TUD-L protocol)."""

    num_src: int = 512  # TUD-L: observed points drawn with replacement (DiffusionReg)
    num_tgt: int | None = None  # TUD-L: model points; None: 1024 (DiffusionReg), num_src with SAME_SIZE_CLOUDS
    mvp_points: int | None = 768  # MVP-RG: farthest-point keypoints per cloud (the MVP-RG baseline's)
    normals: bool = False  # also return src/tgt normals (for PPF-style features)
    train_split: str = "train_real"  # tudl:PATH training split
    test_split: str = "test"  # tudl:PATH test split
    train_frames_per_object: int | None = None  # cap on TUD-L training instances per object
    test_frames_per_object: int | None = 200  # TUD-L test instances per object (DiffusionReg: 200)
    noise_std: float = 0.0  # Gaussian noise on the TUD-L source points (normalised units)
    max_train_pairs: int | None = None  # keep only the first N training pairs (debugging)
    max_test_pairs: int | None = None  # keep only N evenly spaced test pairs
    # synthetic TUD-L generator (write_synthetic_tudl); the test set uses seed + 1
    synth_train_frames: int = 100  # frames per object in the synthetic training set
    synth_test_frames: int = 50  # frames per object in the synthetic test set
    synth_image_size: tuple[int, int] = (640, 480)
    synth_objects: list[int] | None = None  # procedural objects (default: all)
    synth_models_dir: str | None = None  # render these BOP models instead (e.g. the real TUD-L ones)
    # synthetic MVP-RG generator (write_synthetic_mvp)
    synth_mvp_train: int = 256
    synth_mvp_test: int = 64
    synth_mvp_points: int = 2048
    max_rotation_deg: float | None = None  # re-pose each target so the GT rotation is <= this (None: as stored)
    data_seed: int = 0  # seed of the generated sets (independent of the training seed)
    # evaluation split: "test" (the dataset's test split) or "val" (a validation split carved from the
    # training data: the last ``val_fraction`` of each object's training instances, held out of training)
    eval_split: str = "test"
    val_fraction: float = 0.2
    # scene-level data (synthetic-3dmatch, synthetic-kitti, 3dmatch:PATH, kitti:PATH; see .scene_data)
    scene_point_limit: int | None = None  # at most this many points per cloud (the scene pipeline's point_limit)
    scene_test_subset: str = "3DMatch"  # 3dmatch test subset: "3DMatch" or "3DLoMatch"
    # synthetic-3dmatch: train / val / test rooms; synthetic-kitti: train / val / test sequences (<= 6 / 2 / 3)
    synth_scene_rooms: tuple[int, int, int] = (3, 1, 2)
    synth_scene_fragments: int = 8  # synthetic-3dmatch: fragments scanned per room; synthetic-kitti: scans per sequence
    extra: dict[str, Any] = field(default_factory=dict)  # reserved

    def to_dict(self) -> dict[str, Any]:
        """A JSON-compatible dict (``synth_image_size`` as a list)."""
        d = asdict(self)
        d["synth_image_size"] = list(self.synth_image_size)
        d["synth_scene_rooms"] = list(self.synth_scene_rooms)
        return d


@dataclass
class DataBundle:
    """The resolved datasets and what the evaluation needs to know about them."""

    spec: str
    kind: str  # "tudl", "mvp", "3dmatch" or "kitti" (the protocol of the metrics)
    train: Dataset
    test: Dataset
    roots: dict[str, str]  # where the data was read from
    length_unit_mm: float | None  # TUD-L: mm per point unit (256), None for MVP-RG
    eval_split: str = "test"  # what ``test`` holds: "test" or "val" (carved from the training data)


def parse_data_spec(spec: str | None) -> tuple[str, str | None]:
    """``"tudl:/x"`` -> ``("tudl", "/x")``; ``None`` -> the built-in synthetic TUD-L set.

    Raises:
        ValueError: unknown kind, or a path given to / missing from the wrong kind.
    """
    if spec is None or spec == "":
        return "synthetic-tudl", None
    kind, sep, path = spec.partition(":")
    if kind not in KINDS:
        raise ValueError(f"unknown data spec {spec!r}; use one of tudl:PATH, mvp:PATH, synthetic-tudl, synthetic-mvp, "
                         "3dmatch:PATH, kitti:PATH, synthetic-3dmatch, synthetic-kitti")
    if kind.startswith("synthetic"):
        if sep:
            raise ValueError(f"{kind} takes no path (got {spec!r}); use --cache-dir to choose where it is written")
        return kind, None
    if not path:
        raise ValueError(f"data spec {spec!r} needs a path: {kind}:PATH")
    return kind, path

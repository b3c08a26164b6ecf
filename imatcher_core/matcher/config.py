"""Configuration of :class:`~imatcher_core.IMatcher`: the paper's defaults, presets and ablation rows."""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

__all__ = ["ABLATIONS", "IMPLEMENTATIONS", "PRESETS", "SCORE_SCALES", "IMatcherConfig"]

#: Values of :attr:`IMatcherConfig.implementation`: the optimised path (:mod:`.fused`) and the plain
#: definition (:mod:`.reference`); the same function.
IMPLEMENTATIONS = ("fused", "reference")

#: Values of :attr:`IMatcherConfig.score_scale`, the scaling of the initial scores S_hat:
#: ``"none"``, the paper's ``S_hat_ij = (h_i)^T h_j`` (Eq. (5)), and
#: ``"sqrt_d"``, ours (the DCP/GeoTransformer scaling), ``S_hat_ij = (h_i)^T h_j / sqrt(d)``.
SCORE_SCALES = ("none", "sqrt_d")


@dataclass(frozen=True)
class IMatcherConfig:
    """Hyper-parameters of :class:`IMatcher`; defaults are the paper's (TUD-L DCP / 3DMatch row)."""

    feature_dim: int = 256  # d: width of every block (paper Table "Training parameters")
    input_dim: int | None = None  # D: width of the backbone features; None means D == d
    k: int = 12  # neighbours of the descriptor-space graph (12 on TUD-L/3DMatch/MVP, 32 on KITTI)
    use_gcnn: bool = True  # ablation "GCNN": EdgeConv local consistency (else a linear projection)
    use_bilateral: bool = True  # ablation "Bi. Match": paired features [h_i, h_i~] in the matchability
    use_global_consistency: bool = True  # ablation "G.C": first-order spatial compatibility + h2
    use_repositioning: bool = True  # ablation "Rep": weighted-Procrustes warp + 3D NN (else argmax S_hat)
    use_gt_in_training: bool = True  # warp with the GT transform in training when it is given (paper)
    num_groups: int = 8  # GroupNorm groups in h1 (paper: "Group Normalization", count unspecified)
    sigma_init: float = 5.0  # initial FOSC temperature; learned as exp(log_sigma)
    procrustes_eps: float = 1e-6  # degeneracy threshold of the guided Procrustes
    implementation: str = "fused"  # "fused" (optimised kernels, the default) or "reference" (the plain definition)
    score_scale: str = "none"  # S_hat scaling: "none" (paper: (h_i)^T h_j) or "sqrt_d" (ours: / sqrt(d))
    # Check the inputs' values (NaN/Inf, empty masks, coordinate scale; one fused host read per call, a
    # sync on a GPU) at the boundary; False for inputs validated upstream: then, as under torch.compile,
    # the forward reads no tensor on the host (shapes, dtypes and devices are always checked).
    validate: bool = True

    def __post_init__(self) -> None:
        for name in ("feature_dim", "k", "num_groups") + (("input_dim",) if self.input_dim is not None else ()):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise TypeError(f"{name} must be an integer, got {value!r}")
        for name in ("use_gcnn", "use_bilateral", "use_global_consistency", "use_repositioning", "use_gt_in_training",
                     "validate"):  # fmt: skip
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name} must be True or False, got {getattr(self, name)!r}")
        for name in ("sigma_init", "procrustes_eps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise TypeError(f"{name} must be a number, got {value!r}")
        d = self.feature_dim
        if d < 4 or d % 4:
            raise ValueError(f"feature_dim must be a positive multiple of 4 (h2/h3 use d/4, d/2), got {d}")
        if d % self.num_groups or (2 * d) % self.num_groups:
            raise ValueError(f"feature_dim={d} must be divisible by num_groups={self.num_groups}")
        if self.k < 1:
            raise ValueError(f"k must be >= 1, got {self.k}")
        if self.input_dim is not None and self.input_dim < 1:
            raise ValueError(f"input_dim must be positive, got {self.input_dim}")
        if self.sigma_init <= 0:
            raise ValueError(f"sigma_init must be positive, got {self.sigma_init}")
        if self.implementation not in IMPLEMENTATIONS:
            raise ValueError(f"implementation must be one of {IMPLEMENTATIONS}, got {self.implementation!r}")
        if self.score_scale not in SCORE_SCALES:
            raise ValueError(f"score_scale must be one of {SCORE_SCALES}, got {self.score_scale!r}")

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> IMatcherConfig:
        """A named configuration from the paper's training table, with overrides.

        Raises:
            ValueError: unknown preset (the message lists the valid ones).
        """
        if name not in PRESETS:
            raise ValueError(f"unknown preset {name!r}; valid presets: {sorted(PRESETS)}")
        return cls(**{**PRESETS[name], **overrides})

    @classmethod
    def ablation(cls, row: str, **overrides: Any) -> IMatcherConfig:
        """The configuration of ablation row ``"a"``..``"e"`` (paper Table "Performance on KITTI")."""
        if row not in ABLATIONS:
            raise ValueError(f"unknown ablation row {row!r}; valid rows: {sorted(ABLATIONS)}")
        return cls(**{**overrides, **ABLATIONS[row]})

    def to_dict(self) -> dict[str, Any]:
        """The fields as a plain dict (for JSON and checkpoints)."""
        return asdict(self)

    def replace(self, **changes: Any) -> IMatcherConfig:
        """A copy with ``changes`` applied (validated again)."""
        return replace(self, **changes)


PRESETS: dict[str, dict[str, Any]] = {
    "tudl_dcp": {"feature_dim": 256, "k": 12},
    "tudl_rpmnet": {"feature_dim": 96, "k": 12},
    "mvp_rg": {"feature_dim": 256, "k": 12},
    "3dmatch": {"feature_dim": 256, "k": 12},
    "kitti": {"feature_dim": 256, "k": 32},
}

# Rows of the paper's ablation table: GCNN, Bi. Match, G.C, Rep.
ABLATIONS: dict[str, dict[str, bool]] = {
    "a": {"use_gcnn": False, "use_bilateral": False, "use_global_consistency": False, "use_repositioning": False},
    "b": {"use_gcnn": True, "use_bilateral": False, "use_global_consistency": False, "use_repositioning": False},
    "c": {"use_gcnn": True, "use_bilateral": True, "use_global_consistency": False, "use_repositioning": False},
    "d": {"use_gcnn": True, "use_bilateral": True, "use_global_consistency": True, "use_repositioning": False},
    "e": {"use_gcnn": True, "use_bilateral": True, "use_global_consistency": True, "use_repositioning": True},
}

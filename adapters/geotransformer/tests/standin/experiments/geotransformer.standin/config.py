"""Stand-in for an experiment's ``config.py``: ``make_cfg()`` returns the module-level config (as upstream's)."""

from types import SimpleNamespace as _ns

_C = _ns(
    seed=7351,
    train=_ns(use_augmentation=True, augmentation_noise=0.005, augmentation_rotation=1.0),
    backbone=_ns(num_stages=3, init_voxel_size=0.05, init_radius=0.125, output_dim=16, fine_level=1),
    model=_ns(num_points_in_patch=12, ground_truth_matching_radius=0.1, num_sinkhorn_iterations=20),
    coarse_matching=_ns(num_correspondences=16, num_targets=16),
    fine_matching=_ns(topk=2, acceptance_radius=0.1, mutual=True, confidence_threshold=0.05, use_dustbin=False,
                      use_global_score=False, correspondence_threshold=3, correspondence_limit=None,
                      num_refinement_steps=5),
    coarse_loss=_ns(positive_margin=0.1, negative_margin=1.4),
    fine_loss=_ns(positive_radius=0.1),
    loss=_ns(weight_coarse_loss=1.0, weight_fine_loss=1.0),
)


def make_cfg():
    return _C

"""What Gaussian-splatting trainers call: confidence weights, depth alignment, L_geo, cameras.

Numpy only; ``priorbake.train.torch_losses`` has the differentiable torch versions
(extra ``torch``). A PGSR-style training step::

    aligned, _, _ = align_depth(prior.depth, rendered_depth, prior.confidence > 0.5)
    prior_normal = normals_from_depth(aligned, K)
    loss = geometric_loss(rendered_normal, depth_normal, rendered_depth,
                          prior_normal, aligned, prior.confidence, iteration)
"""

from __future__ import annotations

from priorbake.train.cameras import (
    focal2fov,
    fov2focal,
    pgsr_camera,
    pgsr_cameras,
    training_size,
)
from priorbake.train.losses import (
    align_depth,
    geometric_loss,
    image_edge_weight,
    normals_from_depth,
)
from priorbake.train.weights import confidence_exponent, confidence_weight

__all__ = [
    "align_depth",
    "confidence_exponent",
    "confidence_weight",
    "focal2fov",
    "fov2focal",
    "geometric_loss",
    "image_edge_weight",
    "normals_from_depth",
    "pgsr_camera",
    "pgsr_cameras",
    "training_size",
]

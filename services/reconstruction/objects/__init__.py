"""Object captures: a short orbit video of one object on a flat surface reconstructed into a
metric object splat, a watertight visual mesh and convex collision pieces (reconstruct_object),
with the acceptance metrics against a ground-truth mesh (compare_to_truth)."""

from services.reconstruction.objects.params import (
    ObjectGates,
    ObjectParams,
    ObjectResult,
    SegmentationParams,
    object_splat_preset,
)
from services.reconstruction.objects.pipeline import reconstruct_object

__all__ = [
    "ObjectGates",
    "ObjectParams",
    "ObjectResult",
    "SegmentationParams",
    "object_splat_preset",
    "reconstruct_object",
]

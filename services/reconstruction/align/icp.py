"""Scaled trimmed ICP (similarity ICP onto a surface given by a closest-point query) and its
keyword arguments from RobotAlignParams."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from services.core.geometry import Sim3, sim3_error, umeyama
from services.reconstruction.align.params import RobotAlignParams


@dataclass(frozen=True)
class IcpResult:
    """Scaled trimmed ICP: the estimate target_from_source, RMS distance of the kept pairs
    (target units), the kept fraction, iterations run and whether it converged."""

    sim3: Sim3
    residual_rms: float
    kept_fraction: float
    iterations: int
    converged: bool
    distances: npt.NDArray[np.float64] = field(repr=False)


def scaled_icp(
    source: npt.ArrayLike,
    closest: Callable[[npt.NDArray], tuple[npt.NDArray, npt.NDArray]],
    initial: Sim3,
    *,
    iterations: int = 60,
    max_correspondence: float = 0.05,
    trim_fraction: float = 0.9,
    mad_factor: float = 3.0,
    min_threshold: float = 0.003,
    tolerance: float = 1e-6,
) -> IcpResult:
    """Similarity ICP from source points (N, 3) onto a surface given by `closest` (points ->
    (closest points, distances), target frame), starting at `initial` (target_from_source).

    Each iteration re-solves Umeyama (with scale) from the source points to their closest
    surface points, keeping only pairs closer than min(max_correspondence, mad_factor x the
    robust spread of the distances), never below min_threshold; once that converges, a
    second phase also trims to the trim_fraction quantile of the distances: the robust
    trimming discards mask leakage and SfM outliers. A phase stops when the estimate moves
    less than `tolerance` (relative: meters per meter of spread, radians, scale) or after
    `iterations`; `converged` reports the second phase."""
    src = np.asarray(source, dtype=np.float64)

    def threshold(distances: npt.NDArray, trim: bool) -> float:
        limit = min(max_correspondence, mad_factor * 1.4826 * float(np.median(distances)))
        if trim:
            limit = min(limit, float(np.quantile(distances, trim_fraction)))
        return max(min_threshold, limit)

    current = initial
    placed = initial.apply(src)
    spread = max(float(np.linalg.norm(placed - placed.mean(0), axis=1).max()), 1e-9)
    converged = False
    iteration = 0
    # Two phases: first only outliers by the robust spread are dropped, so the far pairs that
    # carry a sliding offset still pull (a quantile trim from the start freezes an offset
    # along flat faces, measured); then the quantile trim sharpens the converged fit.
    for trim in (False, True):
        converged = False
        for _ in range(iterations):
            iteration += 1
            target, distances = closest(current.apply(src))
            kept = distances <= threshold(distances, trim)
            if kept.sum() < 4:
                break
            try:
                update = umeyama(src[kept], target[kept])
            except ValueError:  # the kept points became collinear: keep the last estimate
                break
            step = sim3_error(update, current)
            current = update
            if (
                step.translation_m < tolerance * spread
                and math.radians(step.rotation_deg) < tolerance
                and step.scale_error < tolerance
            ):
                converged = True
                break
    _, distances = closest(current.apply(src))
    kept = distances <= threshold(distances, True) if len(src) else np.zeros(0, dtype=bool)
    rms = float(np.sqrt(np.mean(distances[kept] ** 2))) if kept.any() else float("inf")
    return IcpResult(
        sim3=current,
        residual_rms=rms,
        kept_fraction=float(kept.mean()) if len(src) else 0.0,
        iterations=iteration,
        converged=converged,
        distances=distances,
    )


def icp_options(params: RobotAlignParams) -> dict[str, Any]:
    """scaled_icp keyword arguments from the method's settings."""
    return {
        "iterations": params.icp_iterations,
        "max_correspondence": params.icp_max_correspondence_m,
        "trim_fraction": params.icp_trim_fraction,
        "mad_factor": params.icp_mad_factor,
        "min_threshold": params.icp_min_threshold_m,
        "tolerance": params.icp_tolerance,
    }

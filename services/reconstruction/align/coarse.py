"""Coarse registration without an initial estimate: FPFH features + RANSAC hypotheses (open3d),
ranked after scaled ICP onto the posed robot surface."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import open3d as o3d

from services.core.geometry import Sim3
from services.reconstruction.align.icp import IcpResult, scaled_icp
from services.reconstruction.align.surface import PosedRobotSurface


@dataclass(frozen=True)
class CoarseCandidate:
    """One FPFH + RANSAC hypothesis: target_from_source, its RANSAC fitness (share of source
    points with a target point within 1.5 voxels), the voxel (meters) and scale factor."""

    sim3: Sim3
    fitness: float
    voxel: float
    scale_factor: float
    seed: int


def coarse_register_fpfh(
    source: npt.ArrayLike,
    target: npt.ArrayLike,
    *,
    voxels: Sequence[float] = (0.015, 0.02, 0.03),
    scale_hypotheses: Sequence[float] = (0.8, 0.9, 1.0, 1.1, 1.25),
    seeds: Sequence[int] = (0, 1),
    ransac_iterations: int = 50_000,
    max_scale_change: float = 1.5,
) -> list[CoarseCandidate]:
    """Global registration hypotheses of a source cloud (any scale, e.g. SfM units) onto a
    target cloud (meters) without an initial estimate: FPFH features + RANSAC with a
    scale-aware point-to-point estimator (open3d), for each voxel size, scale factor and
    seed. FPFH radii are metric, so the source is first brought near the target's scale by
    the ratio of RMS radii times the factor (the source may be a partial view of the
    target). RANSAC's own scale may refine that only within max_scale_change: unconstrained
    it collapses the source into a clump that fits anywhere.

    RANSAC fitness alone ranks wrong poses first on sparse, noisy SfM clouds (measured);
    rank the candidates after refinement instead (select_coarse_candidate)."""
    src = np.asarray(source, dtype=np.float64)
    dst = np.asarray(target, dtype=np.float64)
    reg = o3d.pipelines.registration
    guess = _rms_radius(dst) / max(_rms_radius(src), 1e-12)
    candidates = []
    for voxel in voxels:
        target_pcd, target_fpfh = _fpfh(dst, voxel)
        distance = 1.5 * voxel
        for factor in scale_hypotheses:
            pre = Sim3(guess * factor, np.eye(3), np.zeros(3))
            source_pcd, source_fpfh = _fpfh(pre.apply(src), voxel)
            for seed in seeds:
                o3d.utility.random.seed(int(seed))
                answer = reg.registration_ransac_based_on_feature_matching(
                    source_pcd,
                    target_pcd,
                    source_fpfh,
                    target_fpfh,
                    mutual_filter=False,
                    max_correspondence_distance=distance,
                    estimation_method=reg.TransformationEstimationPointToPoint(with_scaling=True),
                    ransac_n=3,
                    checkers=[
                        reg.CorrespondenceCheckerBasedOnEdgeLength(0.9),
                        reg.CorrespondenceCheckerBasedOnDistance(distance),
                    ],
                    criteria=reg.RANSACConvergenceCriteria(ransac_iterations, 0.9999),
                )
                if answer.fitness <= 0:
                    continue
                try:
                    found = Sim3.from_matrix(np.asarray(answer.transformation))
                except ValueError:
                    continue
                if 1 / max_scale_change <= found.scale <= max_scale_change:
                    candidates.append(
                        CoarseCandidate(
                            found.compose(pre), float(answer.fitness), voxel, factor, int(seed)
                        )
                    )
    return candidates


def select_coarse_candidate(
    source: npt.ArrayLike,
    surface: PosedRobotSurface,
    candidates: Sequence[CoarseCandidate],
    *,
    score_distance_m: float = 0.005,
    **icp_options: Any,
) -> tuple[CoarseCandidate | None, IcpResult | None, float]:
    """Refine each candidate by scaled ICP onto the surface and keep the one with the most
    source points within score_distance_m of it: (candidate, its ICP result, that share)."""
    src = np.asarray(source, dtype=np.float64)
    best: tuple[CoarseCandidate | None, IcpResult | None, float] = (None, None, -1.0)
    for candidate in candidates:
        icp = scaled_icp(src, surface.closest_points, candidate.sim3, **icp_options)
        score = float((icp.distances <= score_distance_m).mean())
        if score > best[2]:
            best = (candidate, icp, score)
    return best


def _rms_radius(points: npt.NDArray) -> float:
    return float(np.sqrt(((points - points.mean(0)) ** 2).sum(1).mean()))


def _fpfh(points: npt.NDArray, voxel: float):
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    pcd = pcd.voxel_down_sample(voxel)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2.5 * voxel, max_nn=30))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        pcd, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
    )
    return pcd, fpfh

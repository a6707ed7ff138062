"""The robot-appearance method's settings (RobotAlignParams), shared by ICP, coarse
registration, the silhouette term, the pose search and the method itself."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class RobotAlignParams:
    """The robot-appearance method's settings (meters in the robot base frame, pixels).

    mask_dilation_px: projected robot masks grow by this much (absorbs the initial error).
    mask_max_side: masks are computed on a grid of at most this many cells per side.
    vote_ratio / min_track_length: multi-view voting (see vote_robot_points).
    min_robot_points: fewer voted points than this is infeasible.
    rounds: mask -> vote -> ICP rounds; later rounds mask with the refined estimate.
    icp_*: scaled trimmed ICP (see scaled_icp).
    inlier_threshold_m: a robot point within this of the surface counts as an inlier.
    fpfh_voxels_m / fpfh_scale_hypotheses / fpfh_seeds / ransac_iterations: coarse
        registration hypotheses (used only without an initial estimate), ranked after ICP
        by the share of points within coarse_score_distance_m of the surface.
    reference_points: surface samples the FPFH features of the robot model come from.
    bootstrap_resamples: ICP reruns on resampled robot points that measure the estimate's
        spread (0: not measured).
    silhouette_views / silhouette_max_side / silhouette_max_evals / silhouette_point_weight:
        with masks from a segmentation backend, the estimate is finally refined so the
        projected robot model covers the masks (silhouette_refine) in this many views spread
        over the capture, on a grid of at most silhouette_max_side cells, within this many
        cost evaluations, the point term weighted so (0 views: no silhouette term). Measured
        on a plain white xArm7 (block_into_bowl seed 11, 48 frames 640x480, no stills, masks
        from an oracle): ICP alone 2.57 mm / 0.71 deg; with the term at 160 cells 0.96 mm /
        0.18 deg (5 s), at 320 cells 0.35 mm / 0.034 deg (22 s).
    image_masks / image_mask_silhouette_side: with no backend masks and no anchored estimate,
        the robot estimate is refined by the silhouette term on GrabCut masks of the frames
        seeded by the projected robot (grabcut_masks.refine_with_image_masks), on a grid of
        at most this many cells per side. Measured on a plain white xArm7 (block_into_bowl
        seed 11, 48 frames 640x480, no stills): pose search + ICP 6.45 mm / 0.59 deg / 0.45 %,
        then one GrabCut round 2.51 mm / 0.19 deg / 0.21 % at 160 cells (1.65 mm / 0.14 deg /
        0.13 % at 320 cells, 3-4x the time); the GrabCut masks had IoU 0.95 with the true
        silhouette, seeded at the estimate or at the truth alike. image_mask_restart
        (mm, deg, %): the displacement its spread restarts the silhouette term from.
    seed: RANSAC and surface sampling.
    """

    mask_dilation_px: float = 6.0
    mask_max_side: int = 320
    vote_ratio: float = 0.5
    min_track_length: int = 3
    min_robot_points: int = 30
    rounds: int = 2
    icp_iterations: int = 60
    icp_max_correspondence_m: float = 0.05
    icp_trim_fraction: float = 0.6
    icp_mad_factor: float = 3.0
    icp_min_threshold_m: float = 0.003
    icp_tolerance: float = 1e-6
    inlier_threshold_m: float = 0.01
    fpfh_voxels_m: tuple[float, ...] = (0.015, 0.02, 0.03)
    fpfh_scale_hypotheses: tuple[float, ...] = (0.8, 0.9, 1.0, 1.1, 1.25)
    fpfh_seeds: tuple[int, ...] = (0, 1)
    ransac_iterations: int = 50_000
    coarse_score_distance_m: float = 0.005
    reference_points: int = 20_000
    bootstrap_resamples: int = 16
    silhouette_views: int = 12
    silhouette_max_side: int = 320
    silhouette_max_evals: int = 400
    silhouette_point_weight: float = 0.3
    image_masks: bool = True
    image_mask_silhouette_side: int = 160
    image_mask_restart: tuple[float, float, float] = (6.0, 0.6, 0.6)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.mask_dilation_px < 0 or self.mask_max_side < 16:
            raise ValueError("mask_dilation_px must be >= 0 and mask_max_side >= 16")
        if not 0 < self.vote_ratio <= 1 or self.min_track_length < 1:
            raise ValueError("vote_ratio must be in (0, 1] and min_track_length >= 1")
        if self.min_robot_points < 4 or self.rounds < 1 or self.icp_iterations < 1:
            raise ValueError("min_robot_points >= 4, rounds >= 1 and icp_iterations >= 1")
        if not 0 < self.icp_trim_fraction <= 1:
            raise ValueError("icp_trim_fraction must be in (0, 1]")
        distances = (
            self.icp_max_correspondence_m,
            self.icp_min_threshold_m,
            self.coarse_score_distance_m,
            *self.fpfh_voxels_m,
        )
        if not self.fpfh_voxels_m or min(distances) <= 0:
            raise ValueError("distances and voxel sizes must be positive")
        if self.bootstrap_resamples < 0:
            raise ValueError("bootstrap_resamples must be >= 0")
        if self.silhouette_views < 0 or self.silhouette_max_side < 16:
            raise ValueError("silhouette_views must be >= 0 and silhouette_max_side >= 16")
        if self.image_mask_silhouette_side < 16:
            raise ValueError("image_mask_silhouette_side must be >= 16")
        if self.silhouette_max_evals < 1:
            raise ValueError("silhouette_max_evals must be >= 1")
        if not self.fpfh_scale_hypotheses or min(self.fpfh_scale_hypotheses) <= 0:
            raise ValueError("fpfh_scale_hypotheses must be positive factors")

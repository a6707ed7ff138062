"""The silhouette term: refine robot_base_from_sfm so the projected posed robot covers a
segmentation backend's robot masks while the robot's SfM points stay on its surface."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import numpy.typing as npt
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from services.core.geometry import Sim3, sim3_error
from services.reconstruction.align.observations import CameraView, MaskSource, ModelObservations
from services.reconstruction.align.params import RobotAlignParams
from services.reconstruction.align.surface import PosedRobotSurface


def silhouette_refine(
    observations: ModelObservations,
    surface: PosedRobotSurface,
    masks: MaskSource,
    start: Sim3,
    robot_xyz: npt.ArrayLike,
    params: RobotAlignParams | None = None,
) -> tuple[Sim3, dict[str, Any]]:
    """The silhouette term: refine robot_base_from_sfm so the posed robot model, projected
    into params.silhouette_views registered views (evenly over the capture), covers the
    segmentation backend's robot masks, while the robot's SfM points stay on its surface.

    Cost = mean over the views of (1 - IoU(projected model, mask)) + mean of the squared
    point-to-surface distances, each clipped at inlier_threshold_m and divided by its square
    (so a point term of 1 means every point is off). Powell's method over a 7-parameter
    correction (rotation vector in degrees, translation in millimetres, log scale in percent)
    applied to `start`. Where the arm has few, noisy SfM points (a plain white arm) the
    silhouettes carry the estimate; the masks must come from real segmentation, not from
    projecting the model with an estimate (that would only confirm the estimate). Returns
    (estimate, {views, cost_start, cost_end, iou_start, iou_end, evaluations})."""
    params = params or RobotAlignParams()
    points = np.asarray(robot_xyz, dtype=np.float64).reshape(-1, 3)
    n = len(observations.views)
    picked = np.unique(np.linspace(0, n - 1, min(params.silhouette_views, n)).round().astype(int))
    views = []
    for k in picked:
        v = observations.views[int(k)]
        stride = max(
            1, math.ceil(max(v.camera.width, v.camera.height) / params.silhouette_max_side)
        )
        views.append(CameraView(v.image_id, v.name, v.camera, v.sfm_from_camera, stride))
    targets = [np.asarray(masks(v), dtype=bool) for v in views]
    clip = params.inlier_threshold_m

    def placed(x: npt.NDArray) -> Sim3:
        rotation = Rotation.from_rotvec(np.radians(x[:3])).as_matrix()
        return Sim3(math.exp(x[6] / 100.0), rotation, x[3:6] / 1000.0).compose(start)

    def ious(estimate: Sim3) -> list[float]:
        out = []
        for view, target in zip(views, targets, strict=True):
            mine = surface.silhouette(view, estimate)
            out.append(float((mine & target).sum() / max((mine | target).sum(), 1)))
        return out

    def cost(x: npt.NDArray) -> float:
        estimate = placed(x)
        _, d = surface.closest_points(estimate.apply(points))
        point_term = float(np.mean(np.minimum(d, clip) ** 2)) / clip**2 if len(d) else 0.0
        return 1.0 - float(np.mean(ious(estimate))) + params.silhouette_point_weight * point_term

    x0 = np.zeros(7)
    cost_start = cost(x0)
    answer = minimize(
        cost,
        x0,
        method="Powell",
        options={"xtol": 0.02, "ftol": 1e-5, "maxfev": params.silhouette_max_evals},
    )
    best = answer.x if answer.fun <= cost_start else x0
    estimate = placed(best)
    return estimate, {
        "views": len(views),
        "cost_start": cost_start,
        "cost_end": float(min(answer.fun, cost_start)),
        "iou_start": float(np.mean(ious(start))),
        "iou_end": float(np.mean(ious(estimate))),
        "evaluations": int(answer.nfev),
        "step": sim3_error(estimate, start).to_dict(),
    }

"""Robot masks without a learned model: the posed robot projected under the current estimate,
refined per frame by OpenCV GrabCut on the frame's colours (sure foreground: the projection
eroded; sure background: outside it dilated), and the refined masks' agreement with the
projection (IoU), which gates whether they are evidence worth the silhouette term."""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from PIL import Image
from scipy import ndimage
from scipy.spatial.transform import Rotation

from services.core.geometry import Sim3, sim3_error
from services.reconstruction.align.appearance import (
    RobotAlignResult,
    align_by_robot_appearance,
    rms_spread,
)
from services.reconstruction.align.observations import (
    CameraView,
    ModelObservations,
    vote_robot_points,
)
from services.reconstruction.align.params import RobotAlignParams
from services.reconstruction.align.silhouette import silhouette_refine
from services.reconstruction.align.surface import PosedRobotSurface


@dataclass(frozen=True)
class GrabCutParams:
    """How the projected robot seeds GrabCut (image pixels of the full frame).

    sure_foreground_erosion_px: the projection eroded by this much is fixed foreground (the
        estimate's error must be smaller: a robot point outside the true arm there would be
        forced into the mask).
    sure_background_dilation_px: outside the projection grown by this much is fixed
        background; the band in between is decided by the colour models.
    iterations: GrabCut's EM iterations per frame.
    min_foreground_cells: a view whose eroded projection keeps fewer cells than this gives no
        mask (the robot is too small or outside the frame there).
    """

    sure_foreground_erosion_px: float = 10.0
    sure_background_dilation_px: float = 20.0
    iterations: int = 4
    min_foreground_cells: int = 40

    def __post_init__(self) -> None:
        if self.sure_foreground_erosion_px < 0 or self.sure_background_dilation_px <= 0:
            raise ValueError("erosion must be >= 0 and dilation > 0 pixels")
        if self.iterations < 1 or self.min_foreground_cells < 1:
            raise ValueError("iterations and min_foreground_cells must be >= 1")


def _disk(radius: int) -> npt.NDArray[np.bool_]:
    yy, xx = np.mgrid[-radius : radius + 1, -radius : radius + 1]
    return xx**2 + yy**2 <= radius**2


def _frame_on_grid(path: Path, view: CameraView) -> npt.NDArray[np.uint8]:
    """The frame (RGB, uint8) resampled onto the view's mask grid (H', W', 3)."""
    h, w = view.mask_shape
    with Image.open(path) as image:
        rgb = image.convert("RGB")
        if rgb.size != (w, h):
            rgb = rgb.resize((w, h), Image.Resampling.BOX)
        return np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8))


def grabcut_refine(
    image: npt.NDArray[np.uint8],
    projected: npt.NDArray[np.bool_],
    stride: int,
    params: GrabCutParams | None = None,
) -> npt.NDArray[np.bool_] | None:
    """GrabCut of one frame (H, W, 3 uint8 RGB on the mask grid) seeded by the projected robot
    mask (H, W bool): sure foreground the projection eroded, sure background outside it
    dilated (radii in full-frame pixels, divided by `stride`), the band between probable.
    Returns the refined robot mask, or None when the eroded projection is too small or the
    projection leaves too little of the frame for a background colour model (an estimate that
    puts the robot over the whole frame: GrabCut cannot start without background samples)."""
    import cv2  # opencv-python-headless (worker extra)

    params = params or GrabCutParams()
    erode = math.ceil(params.sure_foreground_erosion_px / stride)
    dilate = math.ceil(params.sure_background_dilation_px / stride)
    sure_fg = ndimage.binary_erosion(projected, structure=_disk(erode)) if erode else projected
    if int(sure_fg.sum()) < params.min_foreground_cells:
        return None
    if int((~projected).sum()) < params.min_foreground_cells:
        return None
    maybe = ndimage.binary_dilation(projected, structure=_disk(dilate))
    seeds = np.full(projected.shape, cv2.GC_BGD, dtype=np.uint8)
    seeds[maybe] = cv2.GC_PR_BGD
    seeds[projected] = cv2.GC_PR_FGD
    seeds[sure_fg] = cv2.GC_FGD
    background = np.zeros((1, 65), np.float64)
    foreground = np.zeros((1, 65), np.float64)
    # GrabCut's colour models are seeded by OpenCV's own RNG: fix it, so a job is repeatable.
    cv2.setRNGSeed(0)
    cv2.grabCut(
        image[:, :, ::-1].copy(),
        seeds,
        None,
        background,
        foreground,
        params.iterations,
        cv2.GC_INIT_WITH_MASK,
    )
    return (seeds == cv2.GC_FGD) | (seeds == cv2.GC_PR_FGD)


@dataclass
class GrabCutMasks:
    """A MaskSource (view -> bool mask on its grid): the posed robot projected under
    `estimate` (robot_base_from_sfm) and refined by GrabCut on the view's frame from
    image_dir; cached per view and grid. A view whose frame is missing or where the robot is too
    small gives the projection itself and is not counted in the agreement. `agreement`
    holds per refined view the IoU between the refined and the projected mask."""

    image_dir: Path
    surface: PosedRobotSurface
    estimate: Sim3
    params: GrabCutParams = field(default_factory=GrabCutParams)
    agreement: dict[str, float] = field(default_factory=dict)
    _cache: dict[tuple[str, int], npt.NDArray[np.bool_]] = field(default_factory=dict, repr=False)

    def __call__(self, view: CameraView) -> npt.NDArray[np.bool_]:
        key = (view.name, view.stride)  # the silhouette term asks on a coarser grid
        if key not in self._cache:
            projected = self.surface.silhouette(view, self.estimate)
            path = Path(self.image_dir) / view.name
            refined = None
            if path.is_file():
                refined = grabcut_refine(
                    _frame_on_grid(path, view), projected, view.stride, self.params
                )
            if refined is None:
                refined = projected
            else:
                union = int((refined | projected).sum())
                self.agreement[view.name] = float((refined & projected).sum() / max(union, 1))
            self._cache[key] = refined
        return self._cache[key]

    def summary(self) -> dict[str, Any]:
        """Refined views and their IoU with the projection (mean, min), JSON-ready."""
        values = list(self.agreement.values())
        return {
            "refined_views": len(values),
            "mean_iou": float(np.mean(values)) if values else None,
            "min_iou": float(np.min(values)) if values else None,
        }


def refine_with_image_masks(
    observations: ModelObservations,
    surface: PosedRobotSurface,
    estimate: Sim3,
    image_dir: str | Path,
    params: RobotAlignParams | None = None,
    grabcut: GrabCutParams | None = None,
) -> RobotAlignResult:
    """The robot-appearance estimate refined with masks built from the frames (no learned
    model): GrabCut seeded by the posed robot projected under `estimate`, one mask -> vote
    -> ICP round on them, then the silhouette term. Its uncertainty is measured by starting
    the silhouette term again from the answer displaced by params.image_mask_restart (mm,
    deg, %; once each way): `spread` is the RMS of those refits' sim3_error against the
    answer. An answer the masks pin down is found again from either side; one where the
    term stalled (a flat cost, masks that do not constrain it) is not, and the spread gate
    refuses it. (A split of the views into halves, each started at the answer, measured
    0.6 mm for an answer 5.2 mm off: it stays where it starts.) mask_agreement_iou: mean
    IoU between the GrabCut masks and the model projected under the final estimate in the
    silhouette views (bleeding masks or a wrong estimate keep it low). Infeasible is a
    result."""
    params = params or RobotAlignParams()
    masks = GrabCutMasks(Path(image_dir), surface, estimate, grabcut or GrabCutParams())
    run = dataclasses.replace(
        params,
        rounds=1,
        bootstrap_resamples=0,
        silhouette_max_side=params.image_mask_silhouette_side,
    )
    t0 = time.perf_counter()
    result = align_by_robot_appearance(
        observations, surface, initial=estimate, masks=masks, params=run
    )
    info: dict[str, Any] = {"grabcut": masks.summary(), "seconds": time.perf_counter() - t0}
    if not result.success or run.silhouette_views == 0:
        return dataclasses.replace(result, rounds=(*result.rounds, {"image_masks": info}))
    final = result.robot_base_from_sfm
    robot_xyz = observations.xyz[_voted(observations, masks, run)]
    mm, deg, percent = params.image_mask_restart
    refits = []
    t0 = time.perf_counter()
    for sign in (1.0, -1.0):
        displaced = Sim3(
            1 + sign * percent / 100,
            Rotation.from_rotvec(sign * np.radians(deg) * np.array([0.6, 0.0, 0.8])).as_matrix(),
            sign * np.array([1.0, -1.0, 1.0]) * mm / 1000 / math.sqrt(3),
        ).compose(final)
        refit, _ = silhouette_refine(observations, surface, masks, displaced, robot_xyz, run)
        e = sim3_error(refit, final)
        refits.append((e.translation_mm, e.rotation_deg, e.scale_error_percent))
    spread = rms_spread(refits)
    silhouette = next(r["silhouette"] for r in result.rounds if "silhouette" in r)
    info |= {"restart_s": time.perf_counter() - t0, "restart_spread": spread}
    return dataclasses.replace(
        result,
        initial=estimate,
        spread=spread,
        mask_agreement_iou=float(silhouette["iou_end"]),
        rounds=(*result.rounds, {"image_masks": info}),
        reason=result.reason + f"; refined on GrabCut masks (IoU {silhouette['iou_end']:.2f})",
    )


def _voted(observations: ModelObservations, masks: GrabCutMasks, params: RobotAlignParams):
    """The points the GrabCut masks vote robot (the masks are cached: no second GrabCut)."""
    return vote_robot_points(
        observations, masks, vote_ratio=params.vote_ratio, min_track_length=params.min_track_length
    ).is_robot


def refine_scale_on_image_masks(
    observations: ModelObservations,
    surface: PosedRobotSurface,
    still_result: RobotAlignResult,
    sfm_from_camera: npt.NDArray[np.float64],
    robot_base_from_camera: npt.NDArray[np.float64],
    image_dir: str | Path,
    params: RobotAlignParams | None = None,
    grabcut: GrabCutParams | None = None,
    *,
    max_step_percent: float = 3.0,
) -> RobotAlignResult:
    """One registered still fixes the rotation and where its centre goes; the scale about
    that centre (appearance.fit_scale_about_still's, from the few noisy points: measured
    0.39 % off on a plain white arm, 5.2 mm at the robot base) is refit on the robot's
    outline: GrabCut masks seeded by the projection under `still_result`, a bounded 1-D
    search (within max_step_percent) of the mean IoU of the projected model with them over
    params.silhouette_views views. spread: the two halves of the views (alternate ones)
    fitted alone, RMS of their sim3_error against the answer (a 1-D bounded search over the
    whole interval does not depend on where it starts). Unchanged when the term cannot run."""
    from scipy.optimize import minimize_scalar

    params = params or RobotAlignParams()
    estimate = still_result.robot_base_from_sfm
    if not still_result.success or estimate is None or params.silhouette_views == 0:
        return still_result
    t0 = time.perf_counter()
    rotation = robot_base_from_camera[:3, :3] @ sfm_from_camera[:3, :3].T
    c_sfm, c_robot = sfm_from_camera[:3, 3], robot_base_from_camera[:3, 3]
    masks = GrabCutMasks(Path(image_dir), surface, estimate, grabcut or GrabCutParams())
    n = len(observations.views)
    picked = np.unique(np.linspace(0, n - 1, min(params.silhouette_views, n)).round().astype(int))
    views = []
    for k in picked:
        v = observations.views[int(k)]
        side = max(v.camera.width, v.camera.height)
        stride = max(1, math.ceil(side / params.image_mask_silhouette_side))
        views.append(CameraView(v.image_id, v.name, v.camera, v.sfm_from_camera, stride))
    targets = [masks(v) for v in views]

    def placed(scale: float) -> Sim3:
        return Sim3(float(scale), rotation, c_robot - scale * rotation @ c_sfm)

    def fit(chosen: list[int]) -> tuple[float, float]:
        def cost(log_step: float) -> float:
            at = placed(estimate.scale * math.exp(log_step))
            ious = []
            for k in chosen:
                mine = surface.silhouette(views[k], at)
                union = (mine | targets[k]).sum()
                ious.append(float((mine & targets[k]).sum() / max(union, 1)))
            return 1.0 - float(np.mean(ious))

        bound = math.log1p(max_step_percent / 100)
        answer = minimize_scalar(
            cost, bounds=(-bound, bound), method="bounded", options={"xatol": 1e-4}
        )
        return estimate.scale * math.exp(float(answer.x)), 1.0 - float(answer.fun)

    everything = list(range(len(views)))
    scale, iou = fit(everything)
    final = placed(scale)
    errors = []
    for half in (everything[0::2], everything[1::2]):
        if half:
            e = sim3_error(placed(fit(half)[0]), final)
            errors.append((e.translation_mm, e.rotation_deg, e.scale_error_percent))
    spread = rms_spread(errors)
    info = {
        "grabcut": masks.summary(),
        "scale_step_percent": 100 * (scale / estimate.scale - 1),
        "iou_end": iou,
        "points_spread": still_result.spread,
        "seconds": time.perf_counter() - t0,
    }
    return dataclasses.replace(
        still_result,
        robot_base_from_sfm=final,
        spread=spread,
        mask_agreement_iou=iou,
        rounds=(*still_result.rounds, {"image_mask_scale": info}),
        reason=still_result.reason + f"; scale refit on GrabCut masks (IoU {iou:.2f})",
    )

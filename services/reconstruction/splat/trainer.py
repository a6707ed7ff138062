"""3D Gaussian Splatting training from calibrated images and SfM points (L1 + D-SSIM through
the differentiable rasteriser, adaptive density control, SH schedule, Adam), the COLMAP-model
entry point `train_from_colmap`, and the outputs on disk (`splat.ply`, `train_report.json`)."""

from __future__ import annotations

import importlib.util
import json
import logging
import math
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numba
import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F
from PIL import Image

from services.reconstruction.splat.colmap_data import colmap_training_data
from services.reconstruction.splat.density import RESET_OPACITY, DensityControl, SplatParameters
from services.reconstruction.splat.init import gaussians_from_points, scene_extent
from services.reconstruction.splat.losses import psnr, ssim
from services.reconstruction.splat.params import SplatTrainParams
from services.renderer import Camera, GaussianSet, render, write_ply

log = logging.getLogger(__name__)

ProgressCallback = Callable[[int, float, float], None]
ImageInput = npt.NDArray[Any] | str | Path
SplatStatus = Literal["ok", "diverged"]


@dataclass(frozen=True, eq=False)
class SplatTrainResult:
    """What train_splats produced.

    gaussians: the trained set (world frame of the cameras, meters; SH up to
    params.sh_degree; float32 on the CPU). train_psnr / heldout_psnr: mean per-image PSNR
    (dB, rgb clamped to [0, 1]) over the training / held-out views at the end
    (heldout None without held-out views); heldout_psnr_initial: the same before training.
    iterations: steps taken (fewer than asked when status is 'diverged', a non-finite loss).
    seconds: the whole call; train_seconds: the optimisation loop alone (iterations /
    train_seconds is the training speed). history: one dict per log interval.
    """

    success: bool
    status: SplatStatus
    reason: str
    gaussians: GaussianSet
    train_psnr: float
    heldout_psnr: float | None
    heldout_psnr_initial: float | None
    iterations: int
    seconds: float
    train_seconds: float
    n_gaussians: int
    history: list[dict[str, Any]]
    params: SplatTrainParams
    train_views: int
    heldout_views: int
    resolution: tuple[int, int]
    scene_extent_m: float
    backend: str

    @property
    def iterations_per_second(self) -> float:
        return self.iterations / self.train_seconds if self.train_seconds > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready report (everything but the Gaussians themselves)."""
        return {
            "success": self.success,
            "status": self.status,
            "reason": self.reason,
            "train_psnr": self.train_psnr,
            "heldout_psnr": self.heldout_psnr,
            "heldout_psnr_initial": self.heldout_psnr_initial,
            "iterations": self.iterations,
            "seconds": round(self.seconds, 3),
            "train_seconds": round(self.train_seconds, 3),
            "iterations_per_second": round(self.iterations_per_second, 3),
            "n_gaussians": self.n_gaussians,
            "train_views": self.train_views,
            "heldout_views": self.heldout_views,
            "resolution": list(self.resolution),
            "scene_extent_m": self.scene_extent_m,
            "backend": self.backend,
            "params": self.params.to_dict(),
            "history": self.history,
        }


# ----------------------------------------------------------------------------- views


@dataclass(frozen=True, eq=False)
class _View:
    image: torch.Tensor  # (H, W, 3) float32 in [0, 1], on the training device
    camera: Camera


def _load_image(image: ImageInput) -> np.ndarray:
    if isinstance(image, str | Path):
        with Image.open(image) as im:
            return np.asarray(im.convert("RGB"), dtype=np.float32) / 255.0
    arr = np.asarray(image)
    if arr.dtype == np.uint8:
        return arr.astype(np.float32) / 255.0
    return arr.astype(np.float32, copy=False)


def _prepare_views(
    images: Sequence[ImageInput], cameras: Sequence[Camera], max_width: int, device
) -> list[_View]:
    """Images as float tensors at the training resolution, with cameras rescaled to match."""
    views = []
    for i, (image, camera) in enumerate(zip(images, cameras, strict=True)):
        if not isinstance(camera, Camera):
            raise ValueError(f"cameras[{i}] must be a Camera, got {type(camera).__name__}")
        arr = _load_image(image)
        if arr.ndim != 3 or arr.shape[2] != 3:
            raise ValueError(f"images[{i}] must have shape (H, W, 3), got {arr.shape}")
        h, w = arr.shape[:2]
        if (w, h) != (camera.width, camera.height):
            raise ValueError(
                f"images[{i}] is {w}x{h} but cameras[{i}] is {camera.width}x{camera.height}"
            )
        if not np.isfinite(arr).all():
            raise ValueError(f"images[{i}] has non-finite values")
        tensor = torch.from_numpy(np.ascontiguousarray(np.clip(arr, 0.0, 1.0)))
        if max_width and w > max_width:
            new_w, new_h = max_width, max(1, round(h * max_width / w))
            # Antialiased resampling with pixel-area alignment, matching Camera.scaled.
            tensor = F.interpolate(
                tensor.permute(2, 0, 1)[None], size=(new_h, new_w), mode="bilinear",
                antialias=True, align_corners=False,
            )[0].permute(1, 2, 0).clamp(0.0, 1.0).contiguous()  # fmt: skip
            camera = camera.scaled(new_w, new_h)
        views.append(_View(image=tensor.to(device), camera=camera))
    return views


def _split_views(n: int, holdout_every: int) -> tuple[list[int], list[int]]:
    if holdout_every == 0:
        return list(range(n)), []
    heldout = [i for i in range(n) if i % holdout_every == 0]
    return [i for i in range(n) if i % holdout_every], heldout


def _training_device(backend: str) -> tuple[torch.device, str]:
    if backend in ("numba", "torch"):
        return torch.device("cpu"), backend
    has_gsplat = importlib.util.find_spec("gsplat") is not None
    cuda = torch.cuda.is_available()
    if backend == "gsplat" and not (cuda and has_gsplat):
        raise ValueError(
            "backend='gsplat' needs a CUDA device and the gsplat package "
            f"(cuda available: {cuda}, gsplat installed: {has_gsplat}); use 'auto' or 'numba'"
        )
    if cuda and has_gsplat:
        return torch.device("cuda"), "gsplat"
    return torch.device("cpu"), "numba"


# ----------------------------------------------------------------------------- training


def _means_lr(params: SplatTrainParams, extent: float, iteration: int) -> float:
    """Log-linear decay from lr_means to lr_means_final over the run, times the extent."""
    t = min(max(iteration / max(params.iterations, 1), 0.0), 1.0)
    lr = math.exp((1.0 - t) * math.log(params.lr_means) + t * math.log(params.lr_means_final))
    return lr * extent


def _active_sh_degree(params: SplatTrainParams, iteration: int) -> int:
    if params.sh_degree_interval == 0:
        return params.sh_degree
    return min(params.sh_degree, iteration // params.sh_degree_interval)


def _mean_psnr(
    store: SplatParameters, views: list[_View], degree: int, params: SplatTrainParams,
    backend: str,
) -> float | None:  # fmt: skip
    if not views:
        return None
    with torch.no_grad():
        g = store.gaussians(degree)
        values = [
            psnr(render(g, v.camera, backend=backend, background=params.background).rgb, v.image)
            for v in views
        ]
    return float(np.mean(values))


@contextmanager
def _cpu_threads(count: int, raster: int = 0) -> Iterator[None]:
    """Run with `count` torch threads and `raster` numba threads (0: count; both 0: as they
    are), then restore them."""
    raster = raster or count
    if count == 0 and raster == 0:
        yield
        return
    before = torch.get_num_threads(), numba.get_num_threads()
    if count:
        torch.set_num_threads(count)
    numba.set_num_threads(min(raster, numba.config.NUMBA_NUM_THREADS))
    try:
        yield
    finally:
        torch.set_num_threads(before[0])
        numba.set_num_threads(before[1])


def train_splats(
    images: Sequence[ImageInput],
    cameras: Sequence[Camera],
    init_points: npt.ArrayLike,
    init_colors: npt.ArrayLike,
    params: SplatTrainParams | None = None,
    *,
    progress: ProgressCallback | None = None,
) -> SplatTrainResult:
    """Optimise a Gaussian splat that reproduces `images` seen from `cameras`.

    images: (H, W, 3) float arrays in [0, 1] (uint8 accepted) or image file paths, one per
    camera; cameras: their calibrated pinhole cameras (full intrinsics each, pixels, OpenCV
    axes, world_from_camera in the SfM world frame, meters or any unit: nothing is
    normalised, the scene extent only scales the position learning rate and the density
    thresholds). init_points (M, 3) in that world frame and init_colors (M, 3) in [0, 1]
    seed the Gaussians (usually the SfM points). progress(iteration, loss, psnr) is called
    every params.log_every iterations with the mean loss and mean training-image PSNR (dB)
    over the last interval.

    Density control follows 3DGS (clone small / split large Gaussians whose mean view-space
    positional gradient exceeds the threshold, prune faint ones and, after an opacity reset,
    huge ones; cap at max_gaussians, highest gradients first). The view-space gradient is
    the projected 2D one, recovered from the mean's 3D gradient through the camera Jacobian
    (see screen_gradient_ndc); 3DGS's screen-space size pruning is not done (the backends do
    not report radii). Adam moments follow kept Gaussians; new ones start at zero.

    Deterministic for params.seed on one machine and thread count. A non-finite loss stops
    training and returns status 'diverged' with the last finite parameters. Raises
    ValueError on misuse (mismatched images and cameras, bad shapes)."""
    params = params or SplatTrainParams()
    with _cpu_threads(params.num_threads, params.raster_threads):
        return _train(images, cameras, init_points, init_colors, params, progress)


@dataclass(eq=False)
class _Setup:
    """Everything the optimisation loop works on, built by _set_up."""

    device: torch.device
    backend: str
    views: list[_View]
    train_views: list[_View]
    heldout_views: list[_View]
    extent: float
    rng: np.random.Generator
    store: SplatParameters
    density: DensityControl
    initial_heldout: float | None


@dataclass
class _Loop:
    """What the optimisation loop leaves: status, steps done, history, its seconds."""

    status: SplatStatus = "ok"
    reason: str = "trained"
    done: int = 0
    history: list[dict[str, Any]] = field(default_factory=list)
    train_seconds: float = 0.0


def _train(
    images: Sequence[ImageInput],
    cameras: Sequence[Camera],
    init_points: npt.ArrayLike,
    init_colors: npt.ArrayLike,
    params: SplatTrainParams,
    progress: ProgressCallback | None,
) -> SplatTrainResult:
    started = time.perf_counter()
    setup = _set_up(images, cameras, init_points, init_colors, params)
    loop = _optimise(setup, params, progress)
    return _result(setup, loop, params, started)


def _set_up(
    images: Sequence[ImageInput],
    cameras: Sequence[Camera],
    init_points: npt.ArrayLike,
    init_colors: npt.ArrayLike,
    params: SplatTrainParams,
) -> _Setup:
    """Check the inputs, prepare the views, seed the Gaussians from the points (subsampled,
    seeded, to max_gaussians) and measure the held-out PSNR before training."""
    if len(images) != len(cameras) or not cameras:
        raise ValueError(
            f"need one camera per image and at least one: {len(images)} images, "
            f"{len(cameras)} cameras"
        )
    device, backend = _training_device(params.backend)
    views = _prepare_views(images, cameras, params.max_width, device)
    train_idx, heldout_idx = _split_views(len(views), params.holdout_every)
    if not train_idx:
        raise ValueError(
            f"{len(views)} image(s) with holdout_every={params.holdout_every} leave no "
            "training view"
        )
    train_views = [views[i] for i in train_idx]
    heldout_views = [views[i] for i in heldout_idx]
    extent = scene_extent([v.camera for v in views])

    rng = np.random.default_rng(params.seed)
    generator = torch.Generator().manual_seed(params.seed)
    points = np.asarray(init_points, dtype=np.float64)
    colors = np.asarray(init_colors, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or colors.shape != points.shape:
        raise ValueError(
            f"init_points and init_colors must both be (M, 3), got {points.shape}, {colors.shape}"
        )
    if len(points) > params.max_gaussians:
        pick = np.sort(rng.choice(len(points), params.max_gaussians, replace=False))
        points, colors = points[pick], colors[pick]
    init = gaussians_from_points(
        points, colors, sh_degree=params.sh_degree, opacity=params.init_opacity
    )
    store = SplatParameters(init, params, extent, device)
    density = DensityControl(params, extent, generator)
    initial_heldout = _mean_psnr(store, heldout_views, 0, params, backend)
    log.info(
        "splat training: %d train / %d held-out views at %dx%d, %d initial Gaussians, "
        "extent %.3f m, backend %s, %d iterations",
        len(train_views), len(heldout_views), views[0].camera.width, views[0].camera.height,
        len(store), extent, backend, params.iterations,
    )  # fmt: skip
    return _Setup(
        device, backend, views, train_views, heldout_views, extent, rng, store, density,
        initial_heldout,
    )  # fmt: skip


def _optimise(setup: _Setup, params: SplatTrainParams, progress: ProgressCallback | None) -> _Loop:
    """params.iterations steps over the training views in seeded random order (each view
    once per pass), logging every log_every; stops early at a non-finite loss."""
    store, train_views, backend = setup.store, setup.train_views, setup.backend
    loop = _Loop()
    order: list[int] = []
    window_loss: list[float] = []
    window_psnr: list[float] = []
    loop_started = time.perf_counter()
    for iteration in range(1, params.iterations + 1):
        store.set_means_lr(_means_lr(params, setup.extent, iteration))
        degree = _active_sh_degree(params, iteration)
        if not order:
            order = setup.rng.permutation(len(train_views)).tolist()
        view = train_views[order.pop()]
        out = render(
            store.gaussians(degree), view.camera, backend=backend, background=params.background
        )
        loss = _loss(out.rgb, view.image, params)
        if not torch.isfinite(loss):
            loop.status, loop.reason = "diverged", f"non-finite loss at iteration {iteration}"
            log.warning("splat training stopped: %s", loop.reason)
            break
        loss.backward()
        _step(setup, view, iteration, params)
        loop.done = iteration
        window_loss.append(float(loss.detach()))
        window_psnr.append(psnr(out.rgb, view.image))
        if iteration % params.log_every == 0 or iteration == params.iterations:
            entry = _log_interval(
                setup, params, iteration, degree, window_loss, window_psnr, loop_started
            )
            loop.history.append(entry)
            _log_entry(entry)
            if progress is not None:
                progress(iteration, entry["loss"], entry["train_psnr"])
            window_loss, window_psnr = [], []
    loop.train_seconds = time.perf_counter() - loop_started
    return loop


def _loss(rgb: torch.Tensor, image: torch.Tensor, params: SplatTrainParams) -> torch.Tensor:
    """(1 - lambda) L1 + lambda D-SSIM of a render against its target."""
    l1 = (rgb - image).abs().mean()
    loss = (1.0 - params.lambda_dssim) * l1
    if params.lambda_dssim:
        loss = loss + params.lambda_dssim * (1.0 - ssim(rgb, image))
    return loss


def _step(setup: _Setup, view: _View, iteration: int, params: SplatTrainParams) -> None:
    """After backward: accumulate the view-space gradients, take the Adam step, then
    densify / prune and reset opacities when their intervals come round."""
    store, density = setup.store, setup.density
    densifying = iteration < params.densify_until
    with torch.no_grad():
        if densifying:
            density.accumulate(store, view.camera)
        store.optimizer.step()
        store.optimizer.zero_grad(set_to_none=True)
        if (
            densifying
            and iteration > params.densify_from
            and iteration % params.densify_interval == 0
        ):
            density.densify_and_prune(store, iteration)
        if (
            densifying
            and params.opacity_reset_interval
            and iteration % params.opacity_reset_interval == 0
        ):
            store.reset_opacity(RESET_OPACITY)


def _log_interval(
    setup: _Setup,
    params: SplatTrainParams,
    iteration: int,
    degree: int,
    window_loss: list[float],
    window_psnr: list[float],
    loop_started: float,
) -> dict[str, Any]:
    """One history entry: the interval's mean loss and training PSNR, the Gaussian count,
    the SH degree, the loop's seconds so far and, every eval_every, the held-out PSNR."""
    entry: dict[str, Any] = {
        "iteration": iteration,
        "loss": float(np.mean(window_loss)),
        "train_psnr": float(np.mean(window_psnr)),
        "n_gaussians": len(setup.store),
        "sh_degree": degree,
        "seconds": round(time.perf_counter() - loop_started, 3),
    }
    if params.eval_every and iteration % params.eval_every == 0 and setup.heldout_views:
        entry["heldout_psnr"] = _mean_psnr(
            setup.store, setup.heldout_views, degree, params, setup.backend
        )
    return entry


def _log_entry(entry: dict[str, Any]) -> None:
    log.info(
        "splat iter %d: loss %.4f, train PSNR %.2f dB%s, %d Gaussians",
        entry["iteration"], entry["loss"], entry["train_psnr"],
        f", held-out {entry['heldout_psnr']:.2f} dB" if "heldout_psnr" in entry else "",
        entry["n_gaussians"],
    )  # fmt: skip


def _result(
    setup: _Setup, loop: _Loop, params: SplatTrainParams, started: float
) -> SplatTrainResult:
    """The final PSNRs at the last active SH degree and the trained set on the CPU."""
    store, backend = setup.store, setup.backend
    final_degree = _active_sh_degree(params, max(loop.done, 1))
    train_psnr = _mean_psnr(store, setup.train_views, final_degree, params, backend)
    heldout_psnr = _mean_psnr(store, setup.heldout_views, final_degree, params, backend)
    for entry in setup.density.history:
        log.debug("density control: %s", entry)
    views = setup.views
    return SplatTrainResult(
        success=loop.status == "ok",
        status=loop.status,
        reason=loop.reason,
        gaussians=store.snapshot(),
        train_psnr=float(train_psnr),
        heldout_psnr=heldout_psnr,
        heldout_psnr_initial=setup.initial_heldout,
        iterations=loop.done,
        seconds=time.perf_counter() - started,
        train_seconds=loop.train_seconds,
        n_gaussians=len(store),
        history=loop.history,
        params=params,
        train_views=len(setup.train_views),
        heldout_views=len(setup.heldout_views),
        resolution=(views[0].camera.width, views[0].camera.height),
        scene_extent_m=setup.extent,
        backend=backend,
    )


def train_from_colmap(
    model,
    images_dir: str | Path,
    params: SplatTrainParams | None = None,
    *,
    progress: ProgressCallback | None = None,
) -> SplatTrainResult:
    """train_splats on a COLMAP model (pycolmap.Reconstruction or sparse model folder) and
    the frames it was built from (images_dir): every registered image with its calibrated
    camera, initialised from the model's 3D points. The splat lives in the SfM world frame."""
    data = colmap_training_data(model, images_dir)
    return train_splats(
        data.image_paths, data.cameras, data.points, data.colors, params, progress=progress
    )


def save_splats(result: SplatTrainResult, out_dir: str | Path) -> dict[str, Path]:
    """Write out_dir/splat.ply (standard 3DGS layout) and out_dir/train_report.json (the
    result without the Gaussians, params included for provenance). Returns both paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ply = write_ply(result.gaussians, out / "splat.ply")
    report = out / "train_report.json"
    report.write_text(json.dumps(result.to_dict(), indent=2) + "\n", encoding="utf-8")
    return {"ply": ply, "report": report}

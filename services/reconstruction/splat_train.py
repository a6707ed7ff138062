"""3D Gaussian Splatting training from calibrated images and SfM points (L1 + D-SSIM through
the differentiable rasteriser, adaptive density control, SH schedule, Adam), the COLMAP-model
entry point `train_from_colmap`, and the outputs on disk (`splat.ply`, `train_report.json`)."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import logging
import math
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
import torch
import torch.nn.functional as F

from services.reconstruction.splat_init import gaussians_from_points, scene_extent
from services.renderer import Camera, GaussianSet, render, write_ply
from services.renderer.gaussians import SH_COEFFS_BY_DEGREE, quaternion_to_matrix

log = logging.getLogger(__name__)

TrainBackend = Literal["numba", "torch", "gsplat", "auto"]
TRAIN_BACKENDS = ("numba", "torch", "gsplat", "auto")
ProgressCallback = Callable[[int, float, float], None]
ImageInput = npt.NDArray[Any] | str | Path
SplatStatus = Literal["ok", "diverged"]

# Opacity after a reset (3DGS): low enough that floaters must earn their opacity back.
RESET_OPACITY = 0.01
# A split Gaussian becomes this many children, each 1 / (0.8 * SPLIT_CHILDREN) as large.
SPLIT_CHILDREN = 2
SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
_PARAM_NAMES = ("means", "log_scales", "rotations", "opacity_logits", "sh_dc", "sh_rest")


@dataclass(frozen=True)
class SplatTrainParams:
    """How train_splats optimises (3DGS defaults, schedules shortened for a CPU budget).

    iterations: optimisation steps, one training view each.
    max_width: frames wider than this (pixels) are downscaled, keeping the aspect ratio;
        0 trains at the native resolution. Cameras are rescaled with them.
    max_gaussians: densification never grows the set beyond this count.
    sh_degree: highest SH band trained; sh_degree_interval: one band is added every this
        many iterations, starting from degree 0 (0 = all bands from the start).
    densify_from / densify_until / densify_interval: adaptive density control runs every
        `densify_interval` iterations strictly between the two (iteration numbers).
    densify_grad_threshold: mean view-space positional gradient norm (NDC units, as 3DGS
        accumulates it) above which a Gaussian is cloned (small) or split (large).
    dense_percent: the clone / split boundary, as a fraction of the scene extent (meters).
    prune_opacity: Gaussians fainter than this (peak opacity) are removed at each densify.
    prune_scale_fraction: after the first opacity reset, Gaussians whose largest standard
        deviation exceeds this fraction of the scene extent are removed too.
    opacity_reset_interval: clamp every opacity to 0.01 this often while densifying
        (0 = never, the default: see `preset` for why).
    lr_means / lr_means_final: position learning rate, decaying exponentially over the run,
        multiplied by the scene extent (meters) so it means the same in any unit.
    lr_log_scales, lr_rotations, lr_opacity, lr_sh_dc, lr_sh_rest: Adam learning rates.
    lambda_dssim: weight of D-SSIM = 1 - SSIM in the loss (1 - lambda on L1).
    init_opacity: peak opacity of the Gaussians seeded from SfM points.
    holdout_every: frames i with i % holdout_every == 0 are held out for evaluation
        (0 = train on all frames, no held-out PSNR).
    log_every: history entry, logger line and progress callback every this many iterations.
    eval_every: held-out PSNR every this many iterations (a multiple of log_every; 0 = only
        before and after training).
    background: linear rgb in [0, 1] behind the splat, in training and evaluation.
    backend: renderer backend ('numba' CPU by default; 'auto' trains on CUDA with gsplat
        when both are present, else numba; 'gsplat' requires them).
    seed: seeds the view order (numpy Generator) and split sampling (torch Generator).
    num_threads: CPU threads for torch (loss, SSIM, Adam) while training (restored
        afterwards; 0 = leave the process settings).
    raster_threads: CPU threads for the numba rasteriser's forward and backward (0 = as
        num_threads). Measured on the 2-core machine (119k Gaussians, 320x240, one training
        step): torch 1 + numba 1 thread 330 ms, torch 1 + numba 2 196 ms, both on 2 206 ms;
        an earlier run with both pools on 2 saw 248-866 ms where they contended for the
        cores. So torch keeps 1 thread and the rasteriser, which is 300 of the 330 ms, 2.
    """

    iterations: int = 3000
    max_width: int = 320
    max_gaussians: int = 100_000
    sh_degree: int = 3
    sh_degree_interval: int = 500
    densify_from: int = 300
    densify_until: int = 2000
    densify_interval: int = 100
    densify_grad_threshold: float = 2e-4
    dense_percent: float = 0.01
    prune_opacity: float = 0.005
    prune_scale_fraction: float = 0.1
    opacity_reset_interval: int = 0
    lr_means: float = 1.6e-4
    lr_means_final: float = 1.6e-6
    lr_log_scales: float = 5e-3
    lr_rotations: float = 1e-3
    lr_opacity: float = 5e-2
    lr_sh_dc: float = 2.5e-3
    lr_sh_rest: float = 2.5e-3 / 20.0
    lambda_dssim: float = 0.2
    init_opacity: float = 0.1
    holdout_every: int = 8
    log_every: int = 100
    eval_every: int = 500
    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    backend: TrainBackend = "numba"
    seed: int = 0
    num_threads: int = 1
    raster_threads: int = 2

    def __post_init__(self) -> None:
        ints = {
            "iterations": (1, 1_000_000),
            "max_width": (0, 16384),
            "max_gaussians": (1, 50_000_000),
            "sh_degree_interval": (0, 1_000_000),
            "densify_from": (0, 1_000_000),
            "densify_until": (0, 1_000_000),
            "densify_interval": (1, 1_000_000),
            "opacity_reset_interval": (0, 1_000_000),
            "holdout_every": (0, 1_000_000),
            "log_every": (1, 1_000_000),
            "eval_every": (0, 1_000_000),
            "seed": (0, 2**63 - 1),
            "num_threads": (0, 1024),
            "raster_threads": (0, 1024),
        }
        for name, (lo, hi) in ints.items():
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
                raise ValueError(f"SplatTrainParams.{name} must be an int in [{lo}, {hi}]")
        if self.sh_degree not in SH_COEFFS_BY_DEGREE:
            raise ValueError(f"SplatTrainParams.sh_degree must be 0..3, got {self.sh_degree}")
        if self.max_width and self.max_width < 16:
            raise ValueError("SplatTrainParams.max_width must be 0 (native) or >= 16 pixels")
        if self.densify_until < self.densify_from:
            raise ValueError("SplatTrainParams.densify_until must be >= densify_from")
        if self.holdout_every == 1:
            raise ValueError("SplatTrainParams.holdout_every=1 would hold out every frame")
        if self.eval_every % self.log_every:
            raise ValueError("SplatTrainParams.eval_every must be a multiple of log_every")
        positive = (
            "densify_grad_threshold", "dense_percent", "lr_means", "lr_means_final",
            "lr_log_scales", "lr_rotations", "lr_opacity", "lr_sh_dc", "lr_sh_rest",
        )  # fmt: skip
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"SplatTrainParams.{name} must be a positive number")
        fractions = {
            "lambda_dssim": (0.0, 1.0),
            "prune_opacity": (0.0, 1.0),
            "prune_scale_fraction": (0.0, math.inf),
        }
        for name, (lo, hi) in fractions.items():
            value = getattr(self, name)
            if not (math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"SplatTrainParams.{name} must be in [{lo}, {hi}]")
        if not 0.0 < self.init_opacity < 1.0:
            raise ValueError("SplatTrainParams.init_opacity must be in (0, 1)")
        if self.lr_means_final > self.lr_means:
            raise ValueError("SplatTrainParams.lr_means_final must not exceed lr_means")
        if self.backend not in TRAIN_BACKENDS:
            raise ValueError(
                f"SplatTrainParams.backend must be one of {', '.join(TRAIN_BACKENDS)}, "
                f"got {self.backend!r}"
            )
        bg = tuple(float(v) for v in self.background)
        if len(bg) != 3 or not all(0.0 <= v <= 1.0 for v in bg):
            raise ValueError("SplatTrainParams.background must be three floats in [0, 1]")
        object.__setattr__(self, "background", bg)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> SplatTrainParams:
        """A named budget, optionally with fields overridden.

        demo: 1500 iterations, 320 px wide, up to 50k Gaussians. default: 3000 iterations,
        320 px, up to 100k (the issue's CPU budget). quality: 7000 iterations, 640 px, up to
        300k (meant for gsplat on CUDA; hours on the CPU).
        demo and default never reset opacities: measured on a 60-frame synthetic capture of
        block_into_bowl (bench/splat_train.py, 320x240, 1 thread), a reset at 600 of 1500
        iterations ended at 24.9 dB held-out against 30.3 dB without, and one at 1000 of
        3000 at 27.5 dB against 32.5 dB: a short run cannot win the opacity back. quality
        resets once, at 3000, leaving 4000 iterations to recover (not measured here).
        """
        presets: dict[str, dict[str, Any]] = {
            "demo": {
                "iterations": 1500,
                "max_width": 320,
                "max_gaussians": 50_000,
                "sh_degree_interval": 300,
                "densify_from": 200,
                "densify_until": 1000,
                "opacity_reset_interval": 0,
                "eval_every": 500,
            },
            "default": {},
            "quality": {
                "iterations": 7000,
                "max_width": 640,
                "max_gaussians": 300_000,
                "sh_degree_interval": 1000,
                "densify_from": 500,
                "densify_until": 4500,
                "opacity_reset_interval": 3000,
                "eval_every": 1000,
            },
        }
        if name not in presets:
            raise ValueError(f"unknown preset {name!r}; choose one of {', '.join(presets)}")
        return cls(**{**presets[name], **overrides})

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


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


# ----------------------------------------------------------------------------- loss


@lru_cache(maxsize=8)
def _gaussian_window(size: int, sigma: float, dtype: torch.dtype, device: str) -> torch.Tensor:
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2.0
    w = torch.exp(-(x**2) / (2.0 * sigma**2))
    return (w / w.sum()).to(dtype=dtype, device=device)


def ssim(
    a: torch.Tensor, b: torch.Tensor, *, window: int = SSIM_WINDOW, sigma: float = SSIM_SIGMA
) -> torch.Tensor:
    """Mean structural similarity of two images (H, W, C) with values in [0, 1], using a
    Gaussian window (`window` pixels, std `sigma` pixels) and zero padding as in the 3DGS
    reference; differentiable in both. Returns a scalar tensor (1 for identical images)."""
    if a.shape != b.shape or a.ndim != 3:
        raise ValueError(f"ssim needs two (H, W, C) images of one shape, got {a.shape}, {b.shape}")
    c = a.shape[2]
    x, y = a.permute(2, 0, 1)[None], b.permute(2, 0, 1)[None]
    # One separable blur over all five moment images: far cheaper than five 2D convolutions.
    stack = torch.cat([x, y, x * x, y * y, x * y], dim=1)
    w = _gaussian_window(window, float(sigma), a.dtype, str(a.device))
    n = stack.shape[1]
    pad = window // 2
    blurred = F.conv2d(
        stack, w.view(1, 1, 1, window).expand(n, 1, 1, window), padding=(0, pad), groups=n
    )
    blurred = F.conv2d(
        blurred, w.view(1, 1, window, 1).expand(n, 1, window, 1), padding=(pad, 0), groups=n
    )
    mu_x, mu_y, xx, yy, xy = blurred.split(c, dim=1)
    mu_xx, mu_yy, mu_xy = mu_x * mu_x, mu_y * mu_y, mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    numerator = (2.0 * mu_xy + c1) * (2.0 * (xy - mu_xy) + c2)
    denominator = (mu_xx + mu_yy + c1) * ((xx - mu_xx) + (yy - mu_yy) + c2)
    return (numerator / denominator).mean()


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    """Peak signal-to-noise ratio in dB of two images in [0, 1] (a clamped to [0, 1])."""
    mse = float(((a.detach().clamp(0.0, 1.0) - b).double() ** 2).mean())
    return math.inf if mse == 0.0 else -10.0 * math.log10(mse)


# ----------------------------------------------------------------------------- views


@dataclass(frozen=True, eq=False)
class _View:
    image: torch.Tensor  # (H, W, 3) float32 in [0, 1], on the training device
    camera: Camera


def _load_image(image: ImageInput) -> np.ndarray:
    if isinstance(image, str | Path):
        from PIL import Image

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


# ----------------------------------------------------------------------------- parameters


class _SplatParameters:
    """The optimised tensors (leaf tensors, SH split into dc and rest for their own learning
    rates) and their Adam optimiser; density control replaces rows and remaps Adam state."""

    def __init__(self, init: GaussianSet, params: SplatTrainParams, extent: float, device):
        k = SH_COEFFS_BY_DEGREE[params.sh_degree]
        sh = init.with_sh_degree(params.sh_degree).sh
        values = {
            "means": init.means,
            "log_scales": init.log_scales,
            "rotations": init.rotations,
            "opacity_logits": init.opacity_logits,
            "sh_dc": sh[:, :1],
            "sh_rest": sh[:, 1:k],
        }
        self.values = {
            name: t.detach().to(device=device, dtype=torch.float32).contiguous().requires_grad_()
            for name, t in values.items()
        }
        self.lrs = {
            "means": params.lr_means * extent,
            "log_scales": params.lr_log_scales,
            "rotations": params.lr_rotations,
            "opacity_logits": params.lr_opacity,
            "sh_dc": params.lr_sh_dc,
            "sh_rest": params.lr_sh_rest,
        }
        # sh_rest is (N, 0, 3) at SH degree 0: nothing to optimise.
        self.trained = [n for n in _PARAM_NAMES if n != "sh_rest" or self.values[n].shape[1] > 0]
        groups = [{"params": [self.values[n]], "lr": self.lrs[n], "name": n} for n in self.trained]
        # The fused CPU/CUDA Adam kernel is ~8x faster than foreach on CPU (100k Gaussians:
        # 19 ms vs 150 ms per step); eps as in 3DGS.
        self.optimizer = torch.optim.Adam(groups, lr=0.0, eps=1e-15, fused=True)

    def __len__(self) -> int:
        return self.values["means"].shape[0]

    def gaussians(self, sh_degree: int) -> GaussianSet:
        """The set rendered at this step: SH truncated to the active degree, so the
        rasteriser neither reads nor differentiates the bands not yet trained."""
        v = self.values
        rest = v["sh_rest"][:, : SH_COEFFS_BY_DEGREE[sh_degree] - 1]
        return GaussianSet(
            v["means"], v["log_scales"], v["rotations"], v["opacity_logits"],
            torch.cat([v["sh_dc"], rest], dim=1),
        )  # fmt: skip

    def snapshot(self) -> GaussianSet:
        v = {n: t.detach() for n, t in self.values.items()}
        return GaussianSet(
            v["means"], v["log_scales"], v["rotations"], v["opacity_logits"],
            torch.cat([v["sh_dc"], v["sh_rest"]], dim=1),
        ).to("cpu")  # fmt: skip

    def set_means_lr(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            if group["name"] == "means":
                group["lr"] = lr

    def replace(self, new_values: dict[str, torch.Tensor], source: torch.Tensor) -> None:
        """Swap in new rows: row i of every new tensor continues old row source[i]'s Adam
        moments (source[i] = -1: a new Gaussian, zero moments, as 3DGS starts them)."""
        carried = source >= 0
        rows = source[carried]
        for group in self.optimizer.param_groups:
            old = group["params"][0]
            new = new_values[group["name"]].detach().contiguous().requires_grad_()
            state = self.optimizer.state.pop(old, None)
            if state:
                for key in ("exp_avg", "exp_avg_sq"):
                    moment = state[key].new_zeros(new.shape)
                    moment[carried] = state[key][rows]
                    state[key] = moment
                self.optimizer.state[new] = state
            group["params"][0] = new
            self.values[group["name"]] = new
        for name in _PARAM_NAMES:
            if name not in self.trained:
                self.values[name] = new_values[name].detach().contiguous().requires_grad_()

    def reset_opacity(self, value: float) -> None:
        """Clamp every peak opacity to at most `value` and forget its Adam moments."""
        logits = self.values["opacity_logits"].detach()
        cap = math.log(value / (1.0 - value))
        new = dict(self.values)
        new["opacity_logits"] = torch.minimum(logits, torch.full_like(logits, cap))
        self.replace(new, torch.arange(len(self), device=logits.device))
        state = self.optimizer.state.get(self.values["opacity_logits"])
        if state:
            state["exp_avg"].zero_()
            state["exp_avg_sq"].zero_()


def screen_gradient_ndc(
    means: torch.Tensor, grad_means: torch.Tensor, camera: Camera
) -> torch.Tensor:
    """The view-space (2D) positional gradient of each Gaussian, recovered from its world
    mean gradient (N, 3): the mean reaches the loss through its pixel position p = pi(x)
    (plus smaller terms through the projected covariance and the SH view direction), so
    g3 ~= J^T g2 with J = dp/dx (2 x 3, from the camera Jacobian at the mean); the least-
    squares solution g2 = (J J^T)^-1 J g3 inverts it exactly when only the position term
    acts. Returned (N, 2) in NDC units (pixel gradient x (W/2, H/2)), as 3DGS accumulates."""
    pose = torch.as_tensor(camera.camera_from_world, dtype=means.dtype, device=means.device)
    r = pose[:3, :3]
    p = means @ r.T + pose[:3, 3]
    z = p[:, 2:3].clamp_min(1e-6)
    # Rows of J: du/dx = fx/z (r0 - x/z r2), dv/dx = fy/z (r1 - y/z r2).
    ju = (camera.fx / z) * (r[0] - (p[:, 0:1] / z) * r[2])
    jv = (camera.fy / z) * (r[1] - (p[:, 1:2] / z) * r[2])
    a, b, d = (ju * ju).sum(1), (ju * jv).sum(1), (jv * jv).sum(1)
    bu, bv = (ju * grad_means).sum(1), (jv * grad_means).sum(1)
    det = (a * d - b * b).clamp_min(1e-20)
    gu = (d * bu - b * bv) / det
    gv = (a * bv - b * bu) / det
    return torch.stack([gu * (camera.width / 2.0), gv * (camera.height / 2.0)], dim=1)


class _DensityControl:
    """Adaptive density control of 3DGS: accumulate view-space gradient norms, then clone,
    split and prune at intervals, within the Gaussian budget."""

    def __init__(self, params: SplatTrainParams, extent: float, generator: torch.Generator):
        self.params = params
        self.extent = extent
        self.generator = generator
        self.grad_sum: torch.Tensor | None = None
        self.seen: torch.Tensor | None = None
        self.history: list[dict[str, int]] = []

    def reset(self, n: int, device) -> None:
        self.grad_sum = torch.zeros(n, device=device)
        self.seen = torch.zeros(n, device=device)

    def accumulate(self, store: _SplatParameters, camera: Camera) -> None:
        means = store.values["means"]
        if self.grad_sum is None or self.grad_sum.shape[0] != len(store):
            self.reset(len(store), means.device)
        opacity_grad = store.values["opacity_logits"].grad
        if means.grad is None or opacity_grad is None:
            return
        # A Gaussian that blended into any pixel has a non-zero opacity gradient; 3DGS's
        # visibility filter (radius > 0) is not exposed by every backend.
        visible = opacity_grad != 0
        if not bool(visible.any()):
            return
        g2 = screen_gradient_ndc(means.detach()[visible], means.grad[visible], camera)
        self.grad_sum[visible] += g2.norm(dim=1)
        self.seen[visible] += 1.0

    def densify_and_prune(self, store: _SplatParameters, iteration: int) -> dict[str, int]:
        p = self.params
        v = {n: t.detach() for n, t in store.values.items()}
        n = len(store)
        device = v["means"].device
        if self.grad_sum is None or self.grad_sum.shape[0] != n:
            self.reset(n, device)
        grads = self.grad_sum / self.seen.clamp_min(1.0)
        max_scale = v["log_scales"].exp().max(dim=1).values
        prune = torch.sigmoid(v["opacity_logits"]) < p.prune_opacity
        if p.opacity_reset_interval and iteration > p.opacity_reset_interval:
            prune |= max_scale > p.prune_scale_fraction * self.extent
        candidates = (grads >= p.densify_grad_threshold) & ~prune
        budget = p.max_gaussians - (n - int(prune.sum()))
        chosen = torch.nonzero(candidates).squeeze(1)
        if len(chosen) > budget:
            # Over budget: densify where the gradient is largest (stable sort: deterministic).
            order = torch.sort(grads[chosen], descending=True, stable=True).indices
            chosen = chosen[order[: max(budget, 0)]]
        small = max_scale[chosen] <= p.dense_percent * self.extent
        clone, split = chosen[small], chosen[~small]
        keep = ~prune
        keep[split] = False
        kept = torch.nonzero(keep).squeeze(1)

        # Split: children sampled from the parent Gaussian, each 1/(0.8 k) the parent's size.
        parent = split.repeat(SPLIT_CHILDREN)
        std = v["log_scales"][parent].exp()
        noise = torch.randn(std.shape, generator=self.generator, device="cpu").to(device)
        rot = quaternion_to_matrix(v["rotations"][parent])
        child_means = v["means"][parent] + (rot @ (noise * std)[..., None])[..., 0]
        child_scales = v["log_scales"][parent] - math.log(0.8 * SPLIT_CHILDREN)

        new = {}
        for name, t in v.items():
            if name == "means":
                tail = child_means
            elif name == "log_scales":
                tail = child_scales
            else:
                tail = t[parent]
            new[name] = torch.cat([t[kept], t[clone], tail], dim=0)
        fresh = torch.full((len(clone) + len(parent),), -1, dtype=torch.long, device=device)
        store.replace(new, torch.cat([kept, fresh]))
        self.reset(len(store), device)
        event = {
            "iteration": iteration,
            "cloned": len(clone),
            "split": len(split),
            "pruned": int(prune.sum()),
            "gaussians": len(store),
        }
        self.history.append(event)
        return event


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
    store: _SplatParameters, views: list[_View], degree: int, params: SplatTrainParams,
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
    import numba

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


def _train(
    images: Sequence[ImageInput],
    cameras: Sequence[Camera],
    init_points: npt.ArrayLike,
    init_colors: npt.ArrayLike,
    params: SplatTrainParams,
    progress: ProgressCallback | None,
) -> SplatTrainResult:
    started = time.perf_counter()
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
    store = _SplatParameters(init, params, extent, device)
    density = _DensityControl(params, extent, generator)
    initial_heldout = _mean_psnr(store, heldout_views, 0, params, backend)
    log.info(
        "splat training: %d train / %d held-out views at %dx%d, %d initial Gaussians, "
        "extent %.3f m, backend %s, %d iterations",
        len(train_views), len(heldout_views), views[0].camera.width, views[0].camera.height,
        len(store), extent, backend, params.iterations,
    )  # fmt: skip

    history: list[dict[str, Any]] = []
    order: list[int] = []
    window_loss: list[float] = []
    window_psnr: list[float] = []
    status: SplatStatus = "ok"
    reason = "trained"
    done = 0
    loop_started = time.perf_counter()
    for iteration in range(1, params.iterations + 1):
        store.set_means_lr(_means_lr(params, extent, iteration))
        degree = _active_sh_degree(params, iteration)
        if not order:
            order = rng.permutation(len(train_views)).tolist()
        view = train_views[order.pop()]
        out = render(
            store.gaussians(degree), view.camera, backend=backend, background=params.background
        )
        l1 = (out.rgb - view.image).abs().mean()
        loss = (1.0 - params.lambda_dssim) * l1
        if params.lambda_dssim:
            loss = loss + params.lambda_dssim * (1.0 - ssim(out.rgb, view.image))
        if not torch.isfinite(loss):
            status, reason = "diverged", f"non-finite loss at iteration {iteration}"
            log.warning("splat training stopped: %s", reason)
            break
        loss.backward()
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
        done = iteration
        window_loss.append(float(loss.detach()))
        window_psnr.append(psnr(out.rgb, view.image))
        if iteration % params.log_every == 0 or iteration == params.iterations:
            entry: dict[str, Any] = {
                "iteration": iteration,
                "loss": float(np.mean(window_loss)),
                "train_psnr": float(np.mean(window_psnr)),
                "n_gaussians": len(store),
                "sh_degree": degree,
                "seconds": round(time.perf_counter() - loop_started, 3),
            }
            if params.eval_every and iteration % params.eval_every == 0 and heldout_views:
                entry["heldout_psnr"] = _mean_psnr(store, heldout_views, degree, params, backend)
            history.append(entry)
            log.info(
                "splat iter %d: loss %.4f, train PSNR %.2f dB%s, %d Gaussians",
                iteration, entry["loss"], entry["train_psnr"],
                f", held-out {entry['heldout_psnr']:.2f} dB" if "heldout_psnr" in entry else "",
                entry["n_gaussians"],
            )  # fmt: skip
            if progress is not None:
                progress(iteration, entry["loss"], entry["train_psnr"])
            window_loss, window_psnr = [], []
    train_seconds = time.perf_counter() - loop_started

    final_degree = _active_sh_degree(params, max(done, 1))
    train_psnr = _mean_psnr(store, train_views, final_degree, params, backend)
    heldout_psnr = _mean_psnr(store, heldout_views, final_degree, params, backend)
    for entry in density.history:
        log.debug("density control: %s", entry)
    return SplatTrainResult(
        success=status == "ok",
        status=status,
        reason=reason,
        gaussians=store.snapshot(),
        train_psnr=float(train_psnr),
        heldout_psnr=heldout_psnr,
        heldout_psnr_initial=initial_heldout,
        iterations=done,
        seconds=time.perf_counter() - started,
        train_seconds=train_seconds,
        n_gaussians=len(store),
        history=history,
        params=params,
        train_views=len(train_views),
        heldout_views=len(heldout_views),
        resolution=(views[0].camera.width, views[0].camera.height),
        scene_extent_m=extent,
        backend=backend,
    )


# ----------------------------------------------------------------------------- COLMAP


@dataclass(frozen=True, eq=False)
class ColmapTrainingData:
    """Registered frames of a COLMAP model in training form: image paths sorted by name
    (time order), their cameras (OpenCV convention, SfM world frame) and the SfM points
    (M, 3) with colours (M, 3) in [0, 1]."""

    image_paths: list[Path]
    cameras: list[Camera]
    points: np.ndarray
    colors: np.ndarray
    warnings: list[str] = field(default_factory=list)


def camera_from_colmap(colmap_camera, cam_from_world: np.ndarray) -> Camera:
    """A renderer Camera from a pycolmap camera and the image's 3x4 (or 4x4) cam_from_world
    rigid transform: intrinsics with the principal point moved from COLMAP's convention
    (first pixel centre at 0.5) to integer pixel centres, pose inverted to world_from_camera.
    Distortion parameters are ignored (pinhole)."""
    m = np.eye(4)
    m[:3, :4] = np.asarray(cam_from_world, dtype=np.float64)[:3, :4]
    world_from_camera = np.eye(4)
    world_from_camera[:3, :3] = m[:3, :3].T
    world_from_camera[:3, 3] = -m[:3, :3].T @ m[:3, 3]
    return Camera(
        fx=float(colmap_camera.focal_length_x),
        fy=float(colmap_camera.focal_length_y),
        cx=float(colmap_camera.principal_point_x) - 0.5,
        cy=float(colmap_camera.principal_point_y) - 0.5,
        width=int(colmap_camera.width),
        height=int(colmap_camera.height),
        world_from_camera=world_from_camera,
    )


def colmap_training_data(model, images_dir: str | Path) -> ColmapTrainingData:
    """Cameras, image paths and SfM points of every registered image of `model` (a
    pycolmap.Reconstruction or the path of a COLMAP sparse model folder) whose file is in
    images_dir."""
    import pycolmap

    if not isinstance(model, pycolmap.Reconstruction):
        path = Path(model)
        if not path.is_dir():
            raise ValueError(f"no COLMAP model folder at {path}")
        model = pycolmap.Reconstruction(str(path))
    images_dir = Path(images_dir)
    warnings: list[str] = []
    paths, cameras = [], []
    for image in sorted(model.images.values(), key=lambda im: im.name):
        if not image.has_pose:
            continue
        path = images_dir / image.name
        if not path.is_file():
            raise ValueError(f"registered image {image.name} is not in {images_dir}")
        colmap_camera = model.cameras[image.camera_id]
        if colmap_camera.model_name not in ("PINHOLE", "SIMPLE_PINHOLE"):
            note = f"camera {image.camera_id} is {colmap_camera.model_name}: distortion ignored"
            if note not in warnings:
                warnings.append(note)
        rigid = image.cam_from_world
        rigid = rigid() if callable(rigid) else rigid
        camera = camera_from_colmap(colmap_camera, rigid.matrix())
        from PIL import Image

        with Image.open(path) as im:
            size = im.size
        if size != (camera.width, camera.height):
            camera = camera.scaled(*size)  # frames resized after SfM: same field of view
        paths.append(path)
        cameras.append(camera)
    if not cameras:
        raise ValueError("the COLMAP model has no registered images")
    pts = list(model.points3D.values())
    if not pts:
        raise ValueError("the COLMAP model has no 3D points to initialise the splat from")
    points = np.array([p.xyz for p in pts], dtype=np.float64)
    colors = np.array([p.color for p in pts], dtype=np.float64) / 255.0
    for note in warnings:
        log.warning("colmap_training_data: %s", note)
    return ColmapTrainingData(paths, cameras, points, colors, warnings)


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

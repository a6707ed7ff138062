"""Splat training settings: SplatTrainParams (3DGS defaults, validated) and its named presets
(demo, default, quality)."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

from services.renderer.gaussians import SH_COEFFS_BY_DEGREE

TrainBackend = Literal["numba", "torch", "gsplat", "auto"]
TRAIN_BACKENDS = ("numba", "torch", "gsplat", "auto")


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

        smoke: 400 iterations, 320 px wide, up to 20k Gaussians: the suite's whole-DAG runs and
        quick looks (the splat reaches ~22 dB held-out, above the 18 dB gate, not a twin to
        train policies on). demo: 1500 iterations, 320 px wide, up to 50k Gaussians.
        default: 3000 iterations, 320 px, up to 100k (the issue's CPU budget). quality: 7000
        iterations, 640 px, up to 300k (meant for gsplat on CUDA; hours on the CPU).
        demo and default never reset opacities: measured on a 60-frame synthetic capture of
        block_into_bowl (bench/splat_train.py, 320x240, 1 thread), a reset at 600 of 1500
        iterations ended at 24.9 dB held-out against 30.3 dB without, and one at 1000 of
        3000 at 27.5 dB against 32.5 dB: a short run cannot win the opacity back. quality
        resets once, at 3000, leaving 4000 iterations to recover (not measured here).
        """
        presets: dict[str, dict[str, Any]] = {
            "smoke": {
                "iterations": 400,
                "max_width": 320,
                "max_gaussians": 20_000,
                "sh_degree_interval": 100,
                "densify_from": 100,
                "densify_until": 300,
                "opacity_reset_interval": 0,
                "eval_every": 200,
            },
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

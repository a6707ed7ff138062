"""Image losses and metrics of splat training: SSIM (Gaussian window, as the 3DGS reference) and
PSNR, on (H, W, C) torch images in [0, 1]."""

from __future__ import annotations

import math
from functools import lru_cache

import torch
import torch.nn.functional as F

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5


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

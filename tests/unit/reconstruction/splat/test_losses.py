"""SSIM against a float64 numpy reference: one for identical images, differentiable."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.reconstruction.splat.losses import ssim


def reference_ssim(a: np.ndarray, b: np.ndarray) -> float:
    """SSIM with the full 2D 11x11 Gaussian window (sigma 1.5) and zero padding, per
    channel with scipy: the textbook formula the separable torch version must match."""
    from scipy.ndimage import correlate

    x = np.arange(11) - 5.0
    w = np.exp(-(x**2) / (2 * 1.5**2))
    w2 = np.outer(w, w) / np.outer(w, w).sum()
    values = []
    for c in range(a.shape[2]):
        p, q = a[..., c].astype(np.float64), b[..., c].astype(np.float64)

        def blur(img):
            return correlate(img, w2, mode="constant", cval=0.0)

        mp, mq = blur(p), blur(q)
        vp, vq, cov = blur(p * p) - mp**2, blur(q * q) - mq**2, blur(p * q) - mp * mq
        c1, c2 = 0.01**2, 0.03**2
        values.append(
            ((2 * mp * mq + c1) * (2 * cov + c2)) / ((mp**2 + mq**2 + c1) * (vp + vq + c2))
        )
    return float(np.mean(values))


def test_ssim_matches_reference_is_one_for_identical_images_and_differentiable():
    gen = torch.Generator().manual_seed(0)
    a = torch.rand(40, 50, 3, generator=gen)
    b = (a + 0.3 * torch.randn(40, 50, 3, generator=gen)).clamp(0, 1)
    assert float(ssim(a, a)) == pytest.approx(1.0, abs=1e-6)
    x = b.clone().requires_grad_()
    value = ssim(x, a)
    assert float(value.detach()) == pytest.approx(reference_ssim(b.numpy(), a.numpy()), abs=1e-5)
    assert float(value.detach()) < 0.8
    value.backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().max() > 0
    # A small step along the gradient raises SSIM (the gradient points uphill).
    stepped = ssim(b + 1e-3 * x.grad / x.grad.abs().max(), a)
    assert float(stepped) > float(value.detach())
    with pytest.raises(ValueError, match="ssim"):
        ssim(a, a[:, :, :2])

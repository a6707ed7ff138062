"""The numba backend's hand-written backward against autograd through the torch reference
(float64), and the reference itself against finite differences."""

from __future__ import annotations

import pytest
import torch

from services.renderer import GaussianSet, render
from tests.unit.renderer.conftest import make_camera, make_scene

BACKGROUND = (0.3, 0.5, 0.2)
NAMES = ("means", "log_scales", "rotations", "opacity_logits", "sh")


def weights(height: int, width: int, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    w_rgb = torch.rand(height, width, 3, generator=gen, dtype=torch.float64) - 0.3
    w_alpha = torch.rand(height, width, generator=gen, dtype=torch.float64) - 0.5
    return w_rgb, w_alpha


def gradients(g: GaussianSet, cam, backend: str, dtype, *, seed: int = 0, **kwargs):
    leaves = [t.detach().to(dtype).clone().requires_grad_(True) for t in g.tensors()]
    out = render(GaussianSet(*leaves), cam, backend=backend, background=BACKGROUND, **kwargs)
    w_rgb, w_alpha = weights(cam.height, cam.width, seed)
    loss = (out.rgb.double() * w_rgb).sum() + (out.alpha.double() * w_alpha).sum()
    loss.backward()
    return [leaf.grad.double() for leaf in leaves], out


def relative_error(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm())


@pytest.mark.parametrize(
    "seed, count, scales, opacities",
    [
        (0, 150, (0.02, 0.15), (0.3, 0.95)),  # sparse: partial coverage, background shows
        (1, 900, (0.05, 0.3), (0.5, 0.9999)),  # dense: termination and the 0.99 alpha clamp
    ],
)
def test_numba_backward_matches_autograd_of_the_reference(seed, count, scales, opacities):
    cam = make_camera(64, 48, fx=60)
    g = make_scene(
        cam, count, seed=seed, scale_range_m=scales, opacity_range=opacities,
        sh_degree=3, sh_rest_std=0.3, overscan=2.0,  # off-screen centres exercise the FOV clamp
    )  # fmt: skip
    ref, _ = gradients(g, cam, "torch", torch.float64)
    fast, out = gradients(g, cam, "numba", torch.float32)
    assert out.stats.blended_per_pixel > 1.0
    for name, a, b in zip(NAMES, fast, ref, strict=True):
        assert float(b.abs().max()) > 0, name
        assert relative_error(a, b) < 1e-3, name


def test_lower_sh_degree_leaves_higher_coefficients_without_gradient():
    cam = make_camera(48, 32, fx=45)
    g = make_scene(cam, 120, seed=2, scale_range_m=(0.03, 0.2), sh_degree=3)
    ref, _ = gradients(g, cam, "torch", torch.float64, sh_degree=1)
    fast, _ = gradients(g, cam, "numba", torch.float32, sh_degree=1)
    assert torch.all(fast[4][:, 4:] == 0) and torch.all(ref[4][:, 4:] == 0)
    assert relative_error(fast[4][:, :4], ref[4][:, :4]) < 1e-3


def test_numba_gradients_come_back_in_the_input_dtype_and_depth_has_none():
    cam = make_camera(32, 24, fx=30)
    g = make_scene(cam, 40, seed=3, scale_range_m=(0.05, 0.2), dtype=torch.float64)
    leaves = [t.clone().requires_grad_(True) for t in g.tensors()]
    out = render(GaussianSet(*leaves), cam, backend="numba")
    assert out.rgb.requires_grad and out.alpha.requires_grad and not out.depth.requires_grad
    out.rgb.sum().backward()
    assert all(leaf.grad is not None and leaf.grad.dtype == torch.float64 for leaf in leaves)


def test_reference_gradient_matches_finite_differences():
    cam = make_camera(32, 24, fx=30)
    g = make_scene(cam, 12, seed=4, scale_range_m=(0.1, 0.3), sh_degree=1, dtype=torch.float64)
    gen = torch.Generator().manual_seed(7)
    directions = [torch.randn(t.shape, generator=gen, dtype=torch.float64) for t in g.tensors()]
    w_rgb, w_alpha = weights(cam.height, cam.width, seed=1)

    def loss(step: float) -> torch.Tensor:
        moved = GaussianSet(*(t + step * d for t, d in zip(g.tensors(), directions, strict=True)))
        out = render(moved, cam, backend="torch", background=BACKGROUND)
        return (out.rgb * w_rgb).sum() + (out.alpha * w_alpha).sum()

    grads, _ = gradients(g, cam, "torch", torch.float64, seed=1)
    analytic = sum(float((gr * d).sum()) for gr, d in zip(grads, directions, strict=True))
    h = 1e-6
    numeric = float(loss(h) - loss(-h)) / (2 * h)
    assert numeric == pytest.approx(analytic, rel=1e-4)

"""`render`: the numba backend against the torch reference, occlusion, transformed scenes,
SH degree selection, culling, and misuse errors."""

from __future__ import annotations

import builtins
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from services.renderer import Camera, GaussianSet, render, subset, transform_gaussians
from services.renderer import _gsplat_raster as gsplat_backend
from services.renderer.gaussians import rgb_to_sh_dc
from tests.unit.renderer.conftest import make_camera, make_scene

BACKGROUND = (0.2, 0.4, 0.6)


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    mse = float(((a.double() - b.double()) ** 2).mean())
    return math.inf if mse == 0 else 10.0 * math.log10(1.0 / mse)


def blobs(centres, colours, *, sigma=0.15, opacity=0.999) -> GaussianSet:
    """Round, nearly opaque Gaussians of given world centres and rgb colours."""
    n = len(centres)
    sh = rgb_to_sh_dc(torch.tensor(colours, dtype=torch.float32).reshape(n, 3))[:, None, :]
    return GaussianSet(
        means=torch.tensor(centres, dtype=torch.float32).reshape(n, 3),
        log_scales=torch.full((n, 3), math.log(sigma)),
        rotations=torch.tensor([[1.0, 0.0, 0.0, 0.0]] * n).reshape(n, 4),
        opacity_logits=torch.full((n,), math.log(opacity / (1 - opacity))),
        sh=sh,
    )


def front_camera(width=64, height=48) -> Camera:
    return Camera.look_at((0, 0, 0), (0, 0, 1), up=(0, -1, 0), width=width, height=height, fx=60)


@pytest.mark.parametrize(
    "seed, count, degree, size",
    [(0, 300, 3, (96, 72)), (1, 800, 0, (80, 64)), (2, 1500, 2, (160, 120))],
)
def test_numba_matches_the_torch_reference(seed, count, degree, size):
    cam = make_camera(*size, fx=0.9 * size[0])
    g = make_scene(
        cam,
        count,
        seed=seed,
        sh_degree=degree,
        overscan=1.5,
        sh_rest_std=0.3,
        scale_range_m=(0.01, 0.12),
    )
    fast = render(g, cam, backend="numba", background=BACKGROUND)
    ref32 = render(g, cam, backend="torch", background=BACKGROUND)
    assert psnr(fast.rgb, ref32.rgb) >= 40.0
    # against the float64 reference the per-pixel decisions (thresholds, termination) agree,
    # so alpha matches everywhere; float32 rounding can flip a borderline pixel
    ref = render(g.to(dtype=torch.float64), cam, backend="torch", background=BACKGROUND)
    assert psnr(fast.rgb, ref.rgb) >= 60.0
    torch.testing.assert_close(fast.alpha.double(), ref.alpha, atol=1e-4, rtol=0)
    covered = ref.alpha > 0.5
    torch.testing.assert_close(
        fast.depth[covered].double(), ref.depth[covered], atol=1e-3, rtol=1e-4
    )
    assert fast.stats.tile_pairs == ref.stats.tile_pairs
    assert fast.stats.visible == ref.stats.visible
    assert fast.stats.blended_per_pixel == pytest.approx(ref.stats.blended_per_pixel, rel=1e-3)
    assert ref.alpha.max() > 0.9 and ref.stats.blended_per_pixel > 1.0  # not a trivial image


@pytest.mark.parametrize(
    "seed, count, size, scales, opacities",
    [
        (0, 300, (96, 72), (0.01, 0.12), (0.05, 0.99)),
        (4, 1500, (100, 75), (0.01, 0.12), (0.05, 0.99)),  # partial tiles on both edges
        (3, 1200, (64, 48), (0.05, 0.3), (0.5, 0.9999)),  # dense: pixels terminate
    ],
)
def test_images_only_blend_is_the_float64_blend_to_float32_rounding(
    seed, count, size, scales, opacities
):
    """The render stage's float32 vectorised blend draws what the float64 blend draws:
    the same Gaussians reach the same tiles, colours and alpha within float32 rounding, and
    as 8-bit images at most one level apart on a handful of pixels."""
    cam = make_camera(*size, fx=0.9 * size[0])
    g = make_scene(
        cam, count, seed=seed, sh_degree=2, overscan=1.5, sh_rest_std=0.3,
        scale_range_m=scales, opacity_range=opacities,
    )  # fmt: skip
    with torch.no_grad():
        full = render(g, cam, backend="numba", background=BACKGROUND)
        fast = render(g, cam, backend="numba", background=BACKGROUND, images_only=True)
    assert fast.rgb.dtype == full.rgb.dtype and fast.rgb.shape == full.rgb.shape
    torch.testing.assert_close(fast.rgb, full.rgb, atol=2e-5, rtol=0)
    torch.testing.assert_close(fast.alpha, full.alpha, atol=2e-5, rtol=0)
    covered = full.alpha > 0.5
    torch.testing.assert_close(fast.depth[covered], full.depth[covered], atol=1e-4, rtol=1e-5)
    assert fast.stats.visible == full.stats.visible
    assert fast.stats.tile_pairs == full.stats.tile_pairs
    assert fast.stats.blended_per_pixel == pytest.approx(full.stats.blended_per_pixel, rel=1e-3)
    a = (full.rgb.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8).astype(int)
    b = (fast.rgb.clamp(0, 1).numpy() * 255 + 0.5).astype(np.uint8).astype(int)
    assert np.abs(a - b).max() <= 1
    assert (a != b).mean() < 1e-3
    assert full.stats.blended_per_pixel > 1.0 and float(full.alpha.max()) > 0.9


def test_images_only_exp_is_accurate_over_the_cut():
    from services.renderer._numba_kernels import CUT_SQ, _exp_half_neg32

    for q in np.linspace(0.0, CUT_SQ, 1001, dtype=np.float32):
        assert _exp_half_neg32(q) == pytest.approx(math.exp(-0.5 * float(q)), rel=2e-6)


def test_images_only_refuses_gradients():
    g = blobs([(0.0, 0.0, 2.0)], [(0.5, 0.5, 0.5)])
    g.means.requires_grad_(True)
    with pytest.raises(ValueError, match="no_grad"):
        render(g, front_camera(), backend="numba", images_only=True)
    with torch.no_grad():
        out = render(g, front_camera(), backend="numba", images_only=True)
    assert float(out.alpha.max()) > 0.5


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_near_m_leaves_out_what_is_nearer_as_a_subset_would(backend):
    """near_m culls the Gaussians at or nearer than it (camera z) inside the render, the
    image a subset of the farther ones gives; the numba backend does it in its projection."""
    cam = make_camera(96, 72, fx=86)
    g = make_scene(cam, 600, seed=5, scale_range_m=(0.01, 0.08))
    t = torch.as_tensor(cam.camera_from_world, dtype=g.dtype)
    z = g.means @ t[2, :3] + t[2, 3]
    near = float(z.quantile(0.3))
    with torch.no_grad():
        culled = render(g, cam, backend=backend, background=BACKGROUND, near_m=near)
        farther = render(subset(g, z > near), cam, backend=backend, background=BACKGROUND)
        full = render(g, cam, backend=backend, background=BACKGROUND)
    torch.testing.assert_close(culled.rgb, farther.rgb, atol=1e-6, rtol=0)
    torch.testing.assert_close(culled.alpha, farther.alpha, atol=1e-6, rtol=0)
    assert culled.stats.visible == farther.stats.visible < full.stats.visible
    assert float((culled.rgb - full.rgb).abs().max()) > 0.1
    with pytest.raises(ValueError, match="near_m"):
        render(g, cam, backend=backend, near_m=float("nan"))


def _gsplat_on_cuda() -> bool:
    import importlib.util

    return torch.cuda.is_available() and importlib.util.find_spec("gsplat") is not None


@pytest.mark.skipif(not _gsplat_on_cuda(), reason="needs CUDA and gsplat (a GPU machine)")
def test_gsplat_matches_the_torch_reference():
    size = (160, 120)
    cam = make_camera(*size, fx=0.9 * size[0])
    g = make_scene(cam, 1500, seed=2, sh_degree=3, overscan=1.5, sh_rest_std=0.3)
    fast = render(g.to(device="cuda"), cam, backend="gsplat", background=BACKGROUND)
    ref = render(g, cam, backend="torch", background=BACKGROUND)
    # gsplat's own tiling and its 3-sigma / alpha cut-offs differ slightly from ours.
    assert psnr(fast.rgb.cpu(), ref.rgb) >= 35.0


def test_dense_scene_terminates_like_the_reference():
    cam = make_camera(64, 48, fx=60)
    g = make_scene(cam, 1200, seed=3, scale_range_m=(0.05, 0.3), opacity_range=(0.5, 0.9999))
    ref = render(g.to(dtype=torch.float64), cam, backend="torch", background=BACKGROUND)
    fast = render(g, cam, backend="numba", background=BACKGROUND)
    assert (ref.alpha > 0.999).float().mean() > 0.9  # most pixels hit the transmittance floor
    assert float(ref.alpha.max()) <= 1.0 - 1e-4 + 1e-6
    assert psnr(fast.rgb, ref.rgb) >= 40.0
    torch.testing.assert_close(fast.alpha.double(), ref.alpha, atol=1e-4, rtol=0)


@pytest.mark.parametrize("backend", ["torch", "numba"])
def test_the_nearer_blob_hides_the_farther_one(backend):
    cam = front_camera()
    red, blue = (0.9, 0.1, 0.1), (0.1, 0.1, 0.9)
    # the far blob comes first in the set: order on screen must come from depth alone
    scene = blobs([(0.0, 0.0, 3.0), (0.0, 0.0, 1.5)], [blue, red], sigma=0.2)
    out = render(scene, cam, backend=backend, background=BACKGROUND)
    centre = out.rgb[24, 32]
    torch.testing.assert_close(centre, torch.tensor(red), atol=0.02, rtol=0)
    assert float(out.depth[24, 32]) == pytest.approx(1.5, abs=0.05)
    swapped = blobs([(0.0, 0.0, 1.5), (0.0, 0.0, 3.0)], [blue, red], sigma=0.2)
    out = render(swapped, cam, backend=backend, background=BACKGROUND)
    torch.testing.assert_close(out.rgb[24, 32], torch.tensor(blue), atol=0.02, rtol=0)
    # far from both blobs only the background shows
    torch.testing.assert_close(out.rgb[0, 0], torch.tensor(BACKGROUND), atol=1e-3, rtol=0)
    assert float(out.alpha[0, 0]) < 1e-3


def test_transformed_scene_equals_scene_seen_from_the_inverse_moved_camera():
    cam = make_camera(96, 72, fx=80)
    g = make_scene(cam, 600, seed=4, sh_degree=3, sh_rest_std=0.5, scale_range_m=(0.01, 0.1))
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("xyz", [25, -40, 70], degrees=True).as_matrix()
    t[:3, 3] = [0.4, -1.0, 2.5]
    moved = transform_gaussians(g, t)
    cam_in_moved_world = cam  # camera C in the moved world ...
    cam_in_old_world = cam.with_pose(np.linalg.inv(t) @ cam.world_from_camera)  # ... = T^-1 C
    a = render(moved, cam_in_moved_world, backend="numba", background=BACKGROUND)
    b = render(g, cam_in_old_world, backend="numba", background=BACKGROUND)
    assert psnr(a.rgb, b.rgb) >= 45.0
    torch.testing.assert_close(a.alpha, b.alpha, atol=1e-4, rtol=0)
    # negative control: moving the Gaussians but not their SH changes the picture
    unrotated = GaussianSet(
        moved.means, moved.log_scales, moved.rotations, moved.opacity_logits, g.sh
    )
    c = render(unrotated, cam_in_moved_world, backend="numba", background=BACKGROUND)
    assert psnr(c.rgb, b.rgb) < 35.0


def test_sh_degree_selects_bands():
    cam = make_camera(64, 48, fx=60)
    g = make_scene(cam, 200, seed=5, sh_degree=3, sh_rest_std=0.4, scale_range_m=(0.02, 0.2))
    dc_only = GaussianSet(g.means, g.log_scales, g.rotations, g.opacity_logits, g.sh[:, :1])
    for backend in ("torch", "numba"):
        low = render(g, cam, backend=backend, sh_degree=0)
        torch.testing.assert_close(low.rgb, render(dc_only, cam, backend=backend).rgb)
        assert psnr(render(g, cam, backend=backend).rgb, low.rgb) < 40.0


def test_empty_and_culled_sets_render_the_background():
    cam = front_camera()
    behind = blobs([(0.0, 0.0, -1.0), (0.0, 0.0, 0.005)], [(1, 0, 0), (0, 1, 0)])
    for g in (behind, blobs([], [])):
        for backend in ("torch", "numba"):
            out = render(g, cam, backend=backend, background=BACKGROUND)
            assert out.rgb.shape == (48, 64, 3) and out.alpha.shape == (48, 64)
            torch.testing.assert_close(out.rgb, torch.tensor(BACKGROUND).expand(48, 64, 3))
            assert float(out.alpha.abs().max()) == 0.0 and out.stats.visible == 0


def test_auto_on_cpu_uses_numba_and_keeps_dtype():
    cam = front_camera()
    g = blobs([(0.0, 0.0, 2.0)], [(0.5, 0.5, 0.5)]).to(dtype=torch.float64)
    out = render(g, cam)
    assert out.rgb.dtype == torch.float64 and out.rgb.device.type == "cpu"
    assert math.isfinite(out.stats.blended_per_pixel)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"backend": "opengl"}, "unknown backend"),
        ({"backend": "gsplat"}, "CUDA"),
        ({"sh_degree": 1}, "sh_degree=1"),
        ({"sh_degree": 1.0}, "sh_degree"),
        ({"background": (1.0, 0.0)}, "background"),
        ({"background": "white"}, "background"),
    ],
)
def test_misuse_raises_value_error(kwargs, message):
    g = blobs([(0.0, 0.0, 2.0)], [(0.5, 0.5, 0.5)])
    with pytest.raises(ValueError, match=message):
        render(g, front_camera(), **kwargs)


def test_wrong_argument_types_raise():
    g = blobs([(0.0, 0.0, 2.0)], [(0.5, 0.5, 0.5)])
    with pytest.raises(ValueError, match="GaussianSet"):
        render(g.tensors(), front_camera())
    with pytest.raises(ValueError, match="Camera"):
        render(g, np.eye(4))


def test_missing_gsplat_gives_an_install_hint(monkeypatch):
    real_import = builtins.__import__

    def no_gsplat(name, *args, **kwargs):
        if name == "gsplat" or name.startswith("gsplat."):
            raise ImportError("No module named 'gsplat'")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_gsplat)
    monkeypatch.delitem(__import__("sys").modules, "gsplat", raising=False)
    with pytest.raises(gsplat_backend.GsplatUnavailable, match="pip install gsplat"):
        gsplat_backend.load_gsplat()
    assert not gsplat_backend.gsplat_available()
    assert isinstance(gsplat_backend.GsplatUnavailable("x"), ImportError)


def test_gsplat_adapter_converts_conventions(monkeypatch):
    """The gsplat adapter, driven by a stand-in `gsplat` module that implements gsplat's
    conventions (half-pixel centres, linear scales, opacities in [0, 1], world-to-camera
    view matrices) with the torch reference: the result must equal the reference."""
    calls = {}

    def rasterization(means, quats, scales, opacities, colors, viewmats, Ks, width, height,
                      **kwargs):  # fmt: skip
        calls.update(kwargs)
        k = Ks[0].double().numpy()
        cam = Camera(
            fx=k[0, 0], fy=k[1, 1], cx=k[0, 2] - 0.5, cy=k[1, 2] - 0.5, width=width,
            height=height, world_from_camera=np.linalg.inv(viewmats[0].double().numpy()),
        )  # fmt: skip
        g = GaussianSet(
            means, torch.log(scales), quats, torch.logit(opacities.double()).float(), colors
        )
        bg = tuple(kwargs["backgrounds"][0].tolist())
        rgb, alpha, depth, _ = torch_backend.rasterize(g, cam, bg, kwargs["sh_degree"])
        meta = {"radii": torch.ones(1, len(g), 2), "isect_ids": torch.zeros(17)}
        return torch.cat([rgb, depth[..., None]], -1)[None], alpha[None, ..., None], meta

    from services.renderer import _torch_raster as torch_backend

    fake = type(__import__("sys"))("gsplat")
    fake.rasterization = rasterization
    monkeypatch.setitem(__import__("sys").modules, "gsplat", fake)
    cam = make_camera(48, 32, fx=40)
    g = make_scene(cam, 150, seed=6, sh_degree=2, scale_range_m=(0.03, 0.2))
    rgb, alpha, depth, stats = gsplat_backend.rasterize(g, cam, BACKGROUND, 1)
    ref = render(g, cam, backend="torch", background=BACKGROUND, sh_degree=1)
    assert psnr(rgb, ref.rgb) >= 50.0
    torch.testing.assert_close(alpha, ref.alpha, atol=1e-4, rtol=0)
    torch.testing.assert_close(depth, ref.depth, atol=1e-4, rtol=1e-4)
    assert calls["eps2d"] == 0.3 and calls["near_plane"] == 0.01
    assert calls["render_mode"] == "RGB+ED" and calls["sh_degree"] == 1
    assert stats["tile_pairs"] == 17 and stats["visible"] == 150

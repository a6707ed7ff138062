"""Splat training on a self-consistency scene (images rendered from a known random Gaussian
set, no SfM): PSNR gain on held-out views, density control with consistent Adam state,
SSIM, the view-space gradient, determinism, parameter validation and the COLMAP entry."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from services.reconstruction.splat_init import gaussians_from_points, scene_extent
from services.reconstruction.splat_train import (
    SplatTrainParams,
    _DensityControl,
    _SplatParameters,
    camera_from_colmap,
    colmap_training_data,
    save_splats,
    screen_gradient_ndc,
    ssim,
    train_from_colmap,
    train_splats,
)
from services.renderer import Camera, GaussianSet, read_ply, render
from services.renderer.gaussians import SH_C0

WIDTH, HEIGHT = 96, 72


def make_scene(seed: int = 0, *, gaussians: int = 1500, cameras: int = 16) -> dict:
    """A random ground-truth set filling a 1 m cube, rendered from a ring of cameras at
    1.8 m (96x72, fx 80 px), and an SfM-like start: a third of the true centres with 3 cm
    noise and random (wrong) colours."""
    rng = np.random.default_rng(seed)
    means = rng.uniform(-0.5, 0.5, (gaussians, 3))
    quats = rng.normal(size=(gaussians, 4))
    quats /= np.linalg.norm(quats, axis=1, keepdims=True)
    opacity = rng.uniform(0.5, 0.95, gaussians)
    sh = ((rng.uniform(0.05, 0.95, (gaussians, 3)) - 0.5) / SH_C0)[:, None, :]
    truth = GaussianSet(
        *(
            torch.as_tensor(a, dtype=torch.float32)
            for a in (
                means,
                np.log(rng.uniform(0.03, 0.08, (gaussians, 3))),
                quats,
                np.log(opacity / (1.0 - opacity)),
                sh,
            )
        )
    )
    rig = []
    for i in range(cameras):
        angle = 2.0 * math.pi * i / cameras
        eye = (1.8 * math.cos(angle), 1.8 * math.sin(angle), 0.6 + 0.3 * math.sin(3 * angle))
        rig.append(Camera.look_at(eye, (0, 0, 0), width=WIDTH, height=HEIGHT, fx=80.0))
    images = [render(truth, c, backend="numba").rgb.numpy() for c in rig]
    seeds = rng.choice(gaussians, gaussians // 3, replace=False)
    return {
        "images": images,
        "cameras": rig,
        "points": means[seeds] + rng.normal(0.0, 0.03, (len(seeds), 3)),
        "colors": rng.uniform(0.0, 1.0, (len(seeds), 3)),
    }


def small_params(**overrides) -> SplatTrainParams:
    """A schedule sized for 96x72 frames and a few hundred iterations."""
    values = {
        "iterations": 500,
        "max_width": 0,
        "max_gaussians": 3000,
        "sh_degree": 1,
        "sh_degree_interval": 250,
        "densify_from": 50,
        "densify_until": 400,
        "densify_interval": 50,
        "opacity_reset_interval": 0,
        "holdout_every": 4,
        "log_every": 50,
        "eval_every": 250,
    }
    return SplatTrainParams(**{**values, **overrides})


@pytest.fixture(scope="module")
def scene() -> dict:
    return make_scene()


def test_training_raises_heldout_psnr(scene):
    calls = []
    result = train_splats(
        scene["images"],
        scene["cameras"],
        scene["points"],
        scene["colors"],
        small_params(),
        progress=lambda it, loss, p: calls.append((it, loss, p)),
    )
    # Measured: 16.7 dB at the start, 26.4-27.5 dB after 500 iterations over seeds and
    # scenes (train ~32 dB).
    assert result.success and result.status == "ok"
    assert result.heldout_psnr_initial < 19.0
    assert result.heldout_psnr > 23.0
    assert result.heldout_psnr - result.heldout_psnr_initial > 5.0
    assert result.train_psnr > result.heldout_psnr
    assert (result.train_views, result.heldout_views) == (12, 4)
    assert result.iterations == 500
    assert result.n_gaussians == len(result.gaussians) != len(scene["points"])
    assert result.n_gaussians <= 3000
    assert result.gaussians.sh_degree == 1
    assert [c[0] for c in calls] == list(range(50, 501, 50))
    assert calls[-1][1] < calls[0][1]  # the loss fell
    assert "heldout_psnr" in result.history[4] and "heldout_psnr" not in result.history[0]


def test_density_control_keeps_adam_state_rows_consistent(scene):
    params = small_params(max_gaussians=700, densify_grad_threshold=1e-9)
    init = gaussians_from_points(scene["points"], scene["colors"], sh_degree=1)
    extent = scene_extent(scene["cameras"])
    store = _SplatParameters(init, params, extent, torch.device("cpu"))
    density = _DensityControl(params, extent, torch.Generator().manual_seed(0))
    camera, target = scene["cameras"][1], torch.from_numpy(scene["images"][1])
    for _ in range(2):
        out = render(store.gaussians(1), camera, backend="numba")
        (out.rgb - target).abs().mean().backward()
        density.accumulate(store, camera)
        store.optimizer.step()
        store.optimizer.zero_grad(set_to_none=True)
    before = {n: t.detach().clone() for n, t in store.values.items()}
    moments = {n: store.optimizer.state[t]["exp_avg"].clone() for n, t in store.values.items()}
    n_before = len(store)
    # Make some Gaussians faint enough to prune, some small enough to be cloned (below
    # dense_percent of the extent) rather than split.
    with torch.no_grad():
        store.values["opacity_logits"][:20] = -10.0
        store.values["log_scales"][::2] = math.log(0.5 * params.dense_percent * extent)
    event = density.densify_and_prune(store, iteration=100)

    assert event["pruned"] == 20
    assert event["split"] > 0 and event["cloned"] > 0
    assert len(store) == 700  # the cap, reached exactly
    assert len(store) == n_before - 20 - event["split"] + event["cloned"] + 2 * event["split"]
    for tensor in store.values.values():
        assert tensor.shape[0] == len(store) and tensor.requires_grad and tensor.is_leaf
    for group in store.optimizer.param_groups:
        (param,) = group["params"]
        assert param is store.values[group["name"]]
        state = store.optimizer.state[param]
        assert state["exp_avg"].shape == param.shape == state["exp_avg_sq"].shape
    # Kept rows come first, in their old order, with their old moments; new rows start at 0.
    kept = n_before - 20 - event["split"]
    means = store.values["means"].detach()
    match = torch.cdist(means[:kept].double(), before["means"].double()) == 0
    assert bool(match.any(dim=1).all())
    source = match.double().argmax(dim=1)
    assert bool((source[1:] > source[:-1]).all()) and int(source.min()) >= 20
    adam = store.optimizer.state[store.values["means"]]["exp_avg"]
    torch.testing.assert_close(adam[:kept], moments["means"][source])
    assert adam[kept:].abs().max() == 0 and adam[:kept].abs().max() > 0
    # The optimiser and the renderer keep working on the new set.
    out = render(store.gaussians(1), camera, backend="numba")
    (out.rgb - target).abs().mean().backward()
    store.optimizer.step()
    assert torch.isfinite(store.values["means"]).all()


def test_opacity_reset_caps_opacity_and_clears_its_moments(scene):
    params = small_params()
    init = gaussians_from_points(scene["points"], scene["colors"], sh_degree=0, opacity=0.5)
    store = _SplatParameters(init, params, 2.0, torch.device("cpu"))
    out = render(store.gaussians(0), scene["cameras"][0], backend="numba")
    out.rgb.mean().backward()
    store.optimizer.step()
    store.reset_opacity(0.01)
    opacity = torch.sigmoid(store.values["opacity_logits"].detach())
    assert float(opacity.max()) == pytest.approx(0.01, rel=1e-4)
    state = store.optimizer.state[store.values["opacity_logits"]]
    assert state["exp_avg"].abs().max() == 0
    assert store.optimizer.state[store.values["means"]]["exp_avg"].abs().max() > 0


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


def test_screen_gradient_inverts_the_projection_jacobian():
    camera = Camera.look_at((0.3, -1.5, 0.8), (0, 0, 0), width=WIDTH, height=HEIGHT, fx=80.0)
    gen = torch.Generator().manual_seed(1)
    means = (torch.rand(50, 3, generator=gen, dtype=torch.float64) - 0.5).requires_grad_()
    pixel_grad = torch.randn(50, 2, generator=gen, dtype=torch.float64)
    pose = torch.as_tensor(camera.camera_from_world, dtype=torch.float64)
    cam = means @ pose[:3, :3].T + pose[:3, 3]
    uv = torch.stack(
        [camera.fx * cam[:, 0] / cam[:, 2] + camera.cx, camera.fy * cam[:, 1] / cam[:, 2]], 1
    )
    (uv * pixel_grad).sum().backward()  # a loss whose gradient w.r.t. (u, v) is pixel_grad
    ndc = screen_gradient_ndc(means.detach(), means.grad, camera)
    expected = pixel_grad * torch.tensor([WIDTH / 2.0, HEIGHT / 2.0], dtype=torch.float64)
    torch.testing.assert_close(ndc, expected, rtol=1e-9, atol=1e-9)


def test_same_seed_same_parameters(scene):
    params = small_params(iterations=30, densify_from=5, densify_interval=10, log_every=10)
    args = (scene["images"], scene["cameras"], scene["points"], scene["colors"])
    first = train_splats(*args, params)
    second = train_splats(*args, params)
    other = train_splats(*args, small_params(iterations=30, densify_from=5, densify_interval=10,
                                             log_every=10, seed=1))  # fmt: skip
    assert first.n_gaussians != len(scene["points"])  # density control ran (split noise)
    for a, b in zip(first.gaussians.tensors(), second.gaussians.tensors(), strict=True):
        assert torch.equal(a, b)
    assert first.history == [
        {**e, "seconds": first.history[i]["seconds"]} for i, e in enumerate(second.history)
    ]
    assert first.n_gaussians != other.n_gaussians or not torch.equal(
        first.gaussians.means, other.gaussians.means
    )


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"iterations": 0}, "iterations"),
        ({"sh_degree": 4}, "sh_degree"),
        ({"densify_from": 500, "densify_until": 100}, "densify_until"),
        ({"lr_means": -1.0}, "lr_means"),
        ({"lr_means": 1e-6, "lr_means_final": 1e-5}, "lr_means_final"),
        ({"lambda_dssim": 1.5}, "lambda_dssim"),
        ({"holdout_every": 1}, "holdout_every"),
        ({"eval_every": 250, "log_every": 100}, "eval_every"),
        ({"backend": "opengl"}, "backend"),
        ({"background": (0.0, 2.0, 0.0)}, "background"),
        ({"max_width": 8}, "max_width"),
        ({"init_opacity": 1.0}, "init_opacity"),
        ({"iterations": 2.5}, "iterations"),
    ],
)
def test_params_validation(overrides, match):
    with pytest.raises(ValueError, match=match):
        SplatTrainParams(**overrides)


def test_presets():
    demo, default, quality = (SplatTrainParams.preset(n) for n in ("demo", "default", "quality"))
    assert demo.iterations < default.iterations < quality.iterations
    assert default.max_gaussians == 100_000 and default.max_width == 320
    assert quality.max_width == 640
    assert SplatTrainParams.preset("demo", seed=3).seed == 3
    with pytest.raises(ValueError, match="preset"):
        SplatTrainParams.preset("best")


def test_misuse_raises(scene):
    params = small_params(iterations=2)
    with pytest.raises(ValueError, match="one camera per image"):
        train_splats(scene["images"][:3], scene["cameras"][:2], scene["points"],
                     scene["colors"], params)  # fmt: skip
    small = scene["cameras"][0].scaled(48, 36)
    with pytest.raises(ValueError, match="96x72 but cameras"):
        train_splats(scene["images"][:2], [small, small], scene["points"], scene["colors"], params)
    with pytest.raises(ValueError, match="no training view"):
        train_splats(scene["images"][:1], scene["cameras"][:1], scene["points"],
                     scene["colors"], params)  # fmt: skip


def colmap_model(scene: dict, image_dir: Path):
    """The scene as a pycolmap Reconstruction (PINHOLE, true poses, the noisy seed points)
    with its frames written as PNGs."""
    pycolmap = pytest.importorskip("pycolmap")
    from PIL import Image

    model = pycolmap.Reconstruction()
    first = scene["cameras"][0]
    model.add_camera_with_trivial_rig(
        pycolmap.Camera(
            model="PINHOLE",
            width=first.width,
            height=first.height,
            params=[first.fx, first.fy, first.cx + 0.5, first.cy + 0.5],
            camera_id=1,
        )
    )
    image_dir.mkdir(parents=True, exist_ok=True)
    for i, (camera, image) in enumerate(zip(scene["cameras"], scene["images"], strict=True)):
        name = f"frame_{i:03d}.png"
        Image.fromarray(np.round(image * 255).astype(np.uint8)).save(image_dir / name)
        model.add_image_with_trivial_frame(
            pycolmap.Image(name=name, camera_id=1, image_id=i + 1),
            pycolmap.Rigid3d(camera.camera_from_world[:3]),
        )
    for xyz, rgb in zip(scene["points"], scene["colors"], strict=True):
        model.add_point3D(xyz, pycolmap.Track(), np.round(rgb * 255).astype(np.uint8))
    return model


def test_colmap_cameras_project_like_colmap(scene, tmp_path):
    model = colmap_model(scene, tmp_path / "images")
    data = colmap_training_data(model, tmp_path / "images")
    assert [p.name for p in data.image_paths] == [f"frame_{i:03d}.png" for i in range(16)]
    points = scene["points"][:20]
    for image, camera in zip(sorted(model.images.values(), key=lambda im: im.name),
                             data.cameras, strict=True):  # fmt: skip
        colmap_uv = np.array([image.project_point(p) for p in points])
        ours, _ = camera.project(points)
        np.testing.assert_allclose(ours + 0.5, colmap_uv, atol=1e-9)  # COLMAP: centres at .5
    rigid = model.images[1].cam_from_world()
    again = camera_from_colmap(model.cameras[1], rigid.matrix())
    np.testing.assert_allclose(again.world_from_camera, data.cameras[0].world_from_camera)
    mine, truth = np.lexsort(data.points.T), np.lexsort(scene["points"].T)  # dict order differs
    np.testing.assert_allclose(data.points[mine], scene["points"][truth])
    np.testing.assert_allclose(data.colors[mine], np.round(scene["colors"][truth] * 255) / 255)


def test_train_from_colmap_and_save(scene, tmp_path):
    model = colmap_model(scene, tmp_path / "images")
    model.write(str(tmp_path))  # also readable from the folder
    params = small_params(iterations=20, max_width=48, log_every=10, eval_every=10)
    result = train_from_colmap(tmp_path, tmp_path / "images", params)
    assert result.resolution == (48, 36)
    assert result.heldout_views == 4
    paths = save_splats(result, tmp_path / "out")
    loaded = read_ply(paths["ply"])
    torch.testing.assert_close(loaded.means, result.gaussians.means)
    report = json.loads(paths["report"].read_text())
    assert report["iterations"] == 20 and report["params"]["max_width"] == 48
    assert report["n_gaussians"] == len(loaded)

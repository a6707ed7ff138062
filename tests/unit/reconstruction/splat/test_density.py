"""Adaptive density control: Adam state rows stay consistent through clone / split / prune,
opacity reset, and the view-space gradient against the projection Jacobian."""

from __future__ import annotations

import math

import pytest
import torch

from services.reconstruction.splat.density import (
    DensityControl,
    SplatParameters,
    screen_gradient_ndc,
)
from services.reconstruction.splat.init import gaussians_from_points, scene_extent
from services.renderer import Camera, render
from tests.unit.reconstruction.splat.conftest import HEIGHT, WIDTH, small_params


def test_density_control_keeps_adam_state_rows_consistent(scene):
    params = small_params(max_gaussians=700, densify_grad_threshold=1e-9)
    init = gaussians_from_points(scene["points"], scene["colors"], sh_degree=1)
    extent = scene_extent(scene["cameras"])
    store = SplatParameters(init, params, extent, torch.device("cpu"))
    density = DensityControl(params, extent, torch.Generator().manual_seed(0))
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
    store = SplatParameters(init, params, 2.0, torch.device("cpu"))
    out = render(store.gaussians(0), scene["cameras"][0], backend="numba")
    out.rgb.mean().backward()
    store.optimizer.step()
    store.reset_opacity(0.01)
    opacity = torch.sigmoid(store.values["opacity_logits"].detach())
    assert float(opacity.max()) == pytest.approx(0.01, rel=1e-4)
    state = store.optimizer.state[store.values["opacity_logits"]]
    assert state["exp_avg"].abs().max() == 0
    assert store.optimizer.state[store.values["means"]]["exp_avg"].abs().max() > 0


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

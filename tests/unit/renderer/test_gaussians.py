"""GaussianSet validation, set operations and rigid / similarity transforms (SH rotation)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from services.renderer import (
    GaussianSet,
    concat_gaussians,
    rotate_sh,
    sh_rotation_matrices,
    subset,
    transform_gaussians,
)
from services.renderer.gaussians import quaternion_to_matrix, sh_basis
from tests.unit.renderer.conftest import make_camera, make_scene


def rigid(seed: int) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    m[:3, 3] = np.random.default_rng(seed).normal(size=3)
    return m


def unit_dirs(n: int, seed: int) -> torch.Tensor:
    d = torch.randn(n, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return d / d.norm(dim=1, keepdim=True)


def test_validation_rejects_bad_shapes_dtypes_and_sh_counts():
    g = make_scene(make_camera(), 5)
    with pytest.raises(ValueError, match="means"):
        GaussianSet(g.means[:, :2], g.log_scales, g.rotations, g.opacity_logits, g.sh)
    with pytest.raises(ValueError, match="rotations"):
        GaussianSet(g.means, g.log_scales, g.rotations[:4], g.opacity_logits, g.sh)
    with pytest.raises(ValueError, match="1, 4, 9, 16"):
        GaussianSet(g.means, g.log_scales, g.rotations, g.opacity_logits, g.sh[:, :5])
    with pytest.raises(ValueError, match="float32"):
        GaussianSet(*(t.half() for t in g.tensors()))
    with pytest.raises(ValueError, match=r"opacity_logits is torch\.float64"):
        GaussianSet(g.means, g.log_scales, g.rotations, g.opacity_logits.double(), g.sh)
    with pytest.raises(ValueError, match=r"torch\.Tensor"):
        GaussianSet(g.means.numpy(), g.log_scales, g.rotations, g.opacity_logits, g.sh)


def test_concat_pads_sh_and_subset_selects():
    cam = make_camera()
    a = make_scene(cam, 4, seed=1, sh_degree=0)
    b = make_scene(cam, 3, seed=2, sh_degree=2)
    both = concat_gaussians([a, b])
    assert len(both) == 7 and both.sh_degree == 2
    torch.testing.assert_close(both.sh[:4, :1], a.sh)
    assert torch.all(both.sh[:4, 1:] == 0)
    torch.testing.assert_close(both.means[4:], b.means)
    picked = subset(both, torch.tensor([6, 0]))
    torch.testing.assert_close(picked.means, both.means[[6, 0]])
    masked = subset(both, both.means[:, 2] > 2.0)
    assert len(masked) == int((both.means[:, 2] > 2.0).sum())
    with pytest.raises(ValueError):
        concat_gaussians([])
    with pytest.raises(ValueError, match="boolean mask"):
        subset(both, torch.ones(3, dtype=torch.bool))


def test_to_changes_dtype_and_keeps_values():
    g = make_scene(make_camera(), 6)
    g64 = g.to(dtype=torch.float64)
    assert g64.dtype == torch.float64 and g64.device.type == "cpu"
    torch.testing.assert_close(g64.sh.float(), g.sh)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sh_rotation_keeps_the_colour_seen_from_every_direction(seed):
    r = Rotation.random(random_state=seed).as_matrix()
    sh = torch.randn(5, 16, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    rotated = rotate_sh(sh, r)
    d = unit_dirs(200, seed)
    before = torch.einsum("nk,gkc->gnc", sh_basis(d, 3), sh)
    after = torch.einsum("nk,gkc->gnc", sh_basis(d @ torch.from_numpy(r).T, 3), rotated)
    torch.testing.assert_close(after, before, atol=1e-10, rtol=0)
    for mat in sh_rotation_matrices(r):  # the real SH basis is orthonormal: D is orthogonal
        np.testing.assert_allclose(mat @ mat.T, np.eye(len(mat)), atol=1e-10)
    # degree 0 is untouched, degree 1 alone rotates like a vector (up to the basis order)
    np.testing.assert_allclose(rotate_sh(sh[:, :1], r), sh[:, :1])


def test_sh_rotation_by_identity_and_composition():
    r1 = Rotation.random(random_state=3).as_matrix()
    r2 = Rotation.random(random_state=4).as_matrix()
    sh = torch.randn(2, 16, 3, dtype=torch.float64)
    torch.testing.assert_close(rotate_sh(sh, np.eye(3)), sh)
    torch.testing.assert_close(rotate_sh(rotate_sh(sh, r1), r2), rotate_sh(sh, r2 @ r1))


def test_transform_moves_means_orientations_and_scales():
    g = make_scene(make_camera(), 20, dtype=torch.float64)
    m = rigid(5)
    scale = 1.7
    out = transform_gaussians(g, m, scale=scale)
    r, t = torch.from_numpy(m[:3, :3]), torch.from_numpy(m[:3, 3])
    torch.testing.assert_close(out.means, scale * g.means @ r.T + t)
    torch.testing.assert_close(out.log_scales, g.log_scales + math.log(scale))

    # covariance: Sigma' = s^2 R Sigma R^T
    def cov(h: GaussianSet) -> torch.Tensor:
        rot = quaternion_to_matrix(h.rotations)
        s = torch.exp(h.log_scales)
        return rot @ torch.diag_embed(s**2) @ rot.transpose(1, 2)

    torch.testing.assert_close(cov(out), scale**2 * r @ cov(g) @ r.T)
    torch.testing.assert_close(out.opacity_logits, g.opacity_logits)


def test_transform_rejects_non_rigid_matrices():
    g = make_scene(make_camera(), 3)
    bad = np.diag([2.0, 2.0, 2.0, 1.0])
    with pytest.raises(ValueError, match="proper rotation"):
        transform_gaussians(g, bad)
    mirror = np.diag([-1.0, 1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="proper rotation"):
        transform_gaussians(g, mirror)
    with pytest.raises(ValueError, match="4x4"):
        transform_gaussians(g, np.eye(3))
    with pytest.raises(ValueError, match="scale"):
        transform_gaussians(g, np.eye(4), scale=0.0)

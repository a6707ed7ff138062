"""Splat training on the self-consistency scene: PSNR gain on held-out views, determinism,
misuse, and the COLMAP entry point with its outputs on disk."""

from __future__ import annotations

import json

import pytest
import torch

from services.reconstruction.splat.trainer import save_splats, train_from_colmap, train_splats
from services.renderer import read_ply
from tests.unit.reconstruction.splat.conftest import colmap_model, small_params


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

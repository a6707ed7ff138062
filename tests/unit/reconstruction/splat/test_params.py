"""SplatTrainParams validation and presets."""

from __future__ import annotations

import pytest

from services.reconstruction.splat.params import SplatTrainParams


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
    names = ("smoke", "demo", "default", "quality")
    smoke, demo, default, quality = (SplatTrainParams.preset(n) for n in names)
    assert smoke.iterations < demo.iterations < default.iterations < quality.iterations
    assert smoke.densify_until < smoke.iterations
    assert default.max_gaussians == 100_000 and default.max_width == 320
    assert quality.max_width == 640
    assert SplatTrainParams.preset("demo", seed=3).seed == 3
    with pytest.raises(ValueError, match="preset"):
        SplatTrainParams.preset("best")

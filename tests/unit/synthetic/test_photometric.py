"""Photometric realism options of the capture generator: the defaults film the classic look
byte for byte (pinned hashes), each option changes the images the way it says, every random
choice follows its seed, and the ground truth records the options used."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from tests.factories.paths import EXAMPLES

pytest.importorskip("pybullet")
av = pytest.importorskip("av")

from services.synthetic import textures as tex  # noqa: E402
from services.synthetic.capture import (  # noqa: E402
    _develop,
    _encode_video,
    _render_exposure,
    plan_capture,
    synthesize_capture,
)
from services.synthetic.photometric import (  # noqa: E402
    ROLLING_SHUTTER_BANDS,
    Photometric,
    add_sensor_noise,
    jpeg_round_trip,
    white_balance_gains,
)

BLOCK = EXAMPLES / "block_into_bowl" / "manifest.json"
TINY = {"frames": 12, "size": (160, 120), "robot": "panda"}
# sha256 of the seed-5 TINY capture, measured before the photometric options existed
# (services/synthetic at commit 75103a1): the defaults must keep every byte.
PINNED = {
    "capture.mp4": "212a9763dd3f60b629f0ee36925e2472c0ab2c99c00109c987ab8723a56eb9be",
    "ground_truth.json": "f94fd65ee4d7edf75029d1630fecf26c974b176fff3eb2dcaf7b4eaa067a04a7",
}


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_default_options_keep_every_byte_of_a_capture(tmp_path: Path):
    synthesize_capture(BLOCK, tmp_path, seed=5, photometric=Photometric(), **TINY)
    assert {name: _sha(tmp_path / name) for name in PINNED} == PINNED
    assert "photometric" not in json.loads((tmp_path / "ground_truth.json").read_text())


def test_options_are_validated():
    for bad in (
        {"specular": -1.0},
        {"white_balance_drift": 0.9},
        {"video_bitrate_kbps": 10},
        {"still_jpeg_quality": 101},
        {"table_material": "glass"},
        {"wall_material": "stone"},
        {"seed": -1},
    ):
        with pytest.raises(ValueError):
            Photometric(**bad)
    assert Photometric().is_default
    assert Photometric(shadows=True, seed=3).changed() == {"shadows": True, "seed": 3}


def test_shadows_and_highlights_change_the_rendered_light():
    """The same view with shadow maps is darker where the robot and clutter block the
    light; a strong specular coefficient brightens the lit surfaces."""
    from services.synthetic.world import Lighting

    plan = plan_capture(BLOCK, seed=2, textured_robot=False, **TINY)
    world = plan.build_world()
    views = {}
    try:
        for name, lighting in {
            "plain": Lighting(),
            "shadows": Lighting(shadows=True),
            "glossy": Lighting(specular=1.5),
        }.items():
            world.lighting = lighting
            views[name] = world.render(plan.camera_pose(3), plan.intrinsics)[0].astype(float)
    finally:
        world.close()
    darker = (views["plain"] - views["shadows"]).mean(axis=2)
    assert (darker > 10).mean() > 0.01 and (darker < -10).mean() < 0.002
    assert views["glossy"].mean() > views["plain"].mean() + 1.0


def test_white_balance_and_exposure_drift_follow_their_seed_and_scale():
    gains = white_balance_gains(np.random.default_rng(1), 120, 0.08, 30)
    assert gains.shape == (120, 3) and np.all(np.abs(np.log(gains)) < 0.08 + 1e-9)
    assert np.ptp(np.log(gains[:, 0])) > 0.02  # it drifts
    again = white_balance_gains(np.random.default_rng(1), 120, 0.08, 30)
    np.testing.assert_array_equal(gains, again)

    base = plan_capture(BLOCK, seed=4, **TINY)
    fixed = plan_capture(BLOCK, seed=4, photometric=Photometric(exposure_drift=0.0), **TINY)
    doubled = plan_capture(BLOCK, seed=4, photometric=Photometric(exposure_drift=2.0), **TINY)
    np.testing.assert_allclose(fixed.gains, 1.0)
    np.testing.assert_allclose(np.log(doubled.gains), 2 * np.log(base.gains))
    wb = plan_capture(BLOCK, seed=4, photometric=Photometric(white_balance_drift=0.1), **TINY)
    other = plan_capture(
        BLOCK, seed=4, photometric=Photometric(white_balance_drift=0.1, seed=9), **TINY
    )
    assert wb.white_balance is not None and not np.allclose(wb.white_balance, other.white_balance)
    # The geometry does not move with the photometric seed.
    np.testing.assert_array_equal(wb.camera_pose(5), other.camera_pose(5))

    linear = np.full((4, 4, 3), 100.0)
    out = _develop(
        linear, 1.0, np.random.default_rng(0), False, white_balance=np.array([1.1, 1.0, 0.9])
    )
    assert out[0, 0].tolist() == [110, 100, 90]


def test_sensor_noise_has_the_asked_spread():
    img = np.full((200, 200, 3), 50.0)
    noisy = add_sensor_noise(img, 4.0, np.random.default_rng(0))
    # read noise 4 levels plus shot noise of variance 0.1 * 4 * 50 = 20 levels^2
    assert np.std(noisy - img) == pytest.approx(np.sqrt(16 + 20), rel=0.05)


def test_jpeg_and_phone_bitrates_lose_detail(tmp_path: Path):
    rng = np.random.default_rng(0)
    img = tex.wood_texture(rng, (120, 160))
    fine = np.abs(jpeg_round_trip(img, 95).astype(float) - img).mean()
    coarse = np.abs(jpeg_round_trip(img, 20).astype(float) - img).mean()
    assert 0 < fine < coarse
    frames = [np.roll(img, 2 * k, axis=1) for k in range(20)]
    _encode_video(tmp_path / "crf.mp4", frames, 30)
    _encode_video(tmp_path / "phone.mp4", frames, 30, bitrate_kbps=60)
    assert (tmp_path / "phone.mp4").stat().st_size < (tmp_path / "crf.mp4").stat().st_size


def test_a_rolling_shutter_films_each_band_at_its_row_time():
    options = Photometric(rolling_shutter_ms=30.0)
    plan = plan_capture(BLOCK, seed=1, photometric=options, textured_robot=False, **TINY)
    world = plan.build_world()
    try:
        t = plan.frame_time(6)
        rolled, renders = _render_exposure(plan, world, t)
        height = plan.size[1]
        band = height // ROLLING_SHUTTER_BANDS
        top_time = t + (band / 2 / height - 0.5) * 0.030
        top = world.render(plan.orbit.pose_at(top_time), plan.intrinsics)[0]
        middle = world.render(plan.orbit.pose_at(t), plan.intrinsics)[0]
    finally:
        world.close()
    assert renders == ROLLING_SHUTTER_BANDS
    np.testing.assert_array_equal(rolled[:band], top[:band])
    assert np.abs(rolled[:band].astype(int) - middle[:band]).mean() > 0.5


def test_brick_and_tiles_repeat():
    tiles = tex.tile_texture(np.random.default_rng(0), (480, 480), tiles=12)
    np.testing.assert_array_equal(tiles[:40, :40], tiles[40:80, 120:160])
    brick = tex.brick_texture(np.random.default_rng(0), (512, 1024)).astype(float)
    # A brick course pair further down looks almost the same (only faint tint differs).
    rows = 512 / 16  # not known exactly: compare against the best vertical period
    errors = [np.abs(brick[:200] - brick[p : p + 200]).mean() for p in range(20, 80)]
    assert min(errors) < 0.3 * np.abs(brick[:200] - brick[5:205]).mean(), rows
    plain = tex.plain_texture(np.random.default_rng(0), (64, 64)).astype(float)
    assert plain.std(axis=(0, 1)).max() < 6


def test_a_capture_with_every_option_is_deterministic_and_records_them(tmp_path: Path):
    options = Photometric(
        shadows=True,
        specular=0.8,
        white_balance_drift=0.06,
        sensor_noise=3.0,
        video_bitrate_kbps=400,
        still_jpeg_quality=60,
        rolling_shutter_ms=20.0,
        table_material="tiles",
        wall_material="brick",
    )
    kwargs = {"seed": 3, "frames": 3, "size": (64, 48), "robot": "panda", "motion_blur": True}
    kwargs["textured_robot"] = False
    a = synthesize_capture(BLOCK, tmp_path / "a", photometric=options, **kwargs)
    synthesize_capture(BLOCK, tmp_path / "b", photometric=options, **kwargs)
    for name in ("capture.mp4", "ground_truth.json", "fixed_camera.png", "wrist_camera.png"):
        assert _sha(tmp_path / "a" / name) == _sha(tmp_path / "b" / name), name
    truth = json.loads(a.ground_truth.read_text())
    assert truth["photometric"]["wall_material"] == "brick"
    assert len(truth["frames"][0]["white_balance_rgb"]) == 3
    assert a.renders == 3 * 4 * ROLLING_SHUTTER_BANDS + 2  # blur sub-frames x bands + stills

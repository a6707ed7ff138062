"""Photometric realism options of a synthetic capture (shadows, specular highlights, exposure
and white-balance drift, sensor noise, phone-bitrate H.264, JPEG stills, rolling shutter, table
and wall materials) and the image-formation steps they add. The defaults film the classic look,
byte for byte; every random choice comes from `seed` (or the capture's seed)."""

from __future__ import annotations

import dataclasses
import io
import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

TableMaterial = Literal["wood", "tiles", "plain"]
WallMaterial = Literal["painted", "brick", "tiles"]
TABLE_MATERIALS = ("wood", "tiles", "plain")
WALL_MATERIALS = ("painted", "brick", "tiles")
# Rolling shutter: a frame is rendered as this many horizontal bands, each at its row time.
ROLLING_SHUTTER_BANDS = 8


@dataclass(frozen=True)
class Photometric:
    """How a capture's images are formed, beyond geometry. Defaults: no shadows, TinyRenderer's
    faint specular (0.04), the standard auto-exposure drift, no white-balance drift, no extra
    noise, H.264 at CRF 17, PNG stills, a global shutter, a wood table and painted walls.

    shadows: the directional light casts shadow maps (TinyRenderer).
    specular: the light's specular coefficient (None: 0.04); 0.5-1.0 gives glossy highlights.
    exposure_drift: scale of the auto-exposure drift (0: fixed exposure, 1: about +-12 %).
    white_balance_drift: amplitude of slow per-channel gain drift (0.05: +-5 % per channel).
    sensor_noise: read-noise standard deviation in 8-bit levels, with matching shot noise.
    video_bitrate_kbps: H.264 at this average bitrate (a phone: 1,500-4,000 at 640x480)
        instead of constant quality; video_crf: the constant-quality level otherwise.
    still_jpeg_quality: the deployment stills go through JPEG at this quality (a webcam's
        MJPEG) before they are saved as PNG.
    rolling_shutter_ms: top-to-bottom readout time; each band of rows sees the camera where
        it is at its row's time (frame time = the middle row's).
    table_material / wall_material: wood | tiles | plain, painted | brick | tiles (tiles and
        brick are strictly repetitive textures).
    seed: seeds white balance and sensor noise (None: drawn from the capture's seed).
    """

    shadows: bool = False
    specular: float | None = None
    exposure_drift: float = 1.0
    white_balance_drift: float = 0.0
    sensor_noise: float = 0.0
    video_bitrate_kbps: int | None = None
    video_crf: int = 17
    still_jpeg_quality: int | None = None
    rolling_shutter_ms: float = 0.0
    table_material: TableMaterial = "wood"
    wall_material: WallMaterial = "painted"
    seed: int | None = None

    def __post_init__(self) -> None:
        if self.specular is not None and not 0.0 <= self.specular <= 5.0:
            raise ValueError("specular must be in [0, 5]")
        if not 0.0 <= self.exposure_drift <= 5.0:
            raise ValueError("exposure_drift must be in [0, 5]")
        if not 0.0 <= self.white_balance_drift <= 0.5:
            raise ValueError("white_balance_drift must be in [0, 0.5]")
        if not 0.0 <= self.sensor_noise <= 50.0:
            raise ValueError("sensor_noise must be in [0, 50] levels")
        if self.video_bitrate_kbps is not None and not 50 <= self.video_bitrate_kbps <= 100_000:
            raise ValueError("video_bitrate_kbps must be in [50, 100000]")
        if not 0 <= self.video_crf <= 51:
            raise ValueError("video_crf must be in [0, 51]")
        if self.still_jpeg_quality is not None and not 5 <= self.still_jpeg_quality <= 100:
            raise ValueError("still_jpeg_quality must be in [5, 100]")
        if not 0.0 <= self.rolling_shutter_ms <= 100.0:
            raise ValueError("rolling_shutter_ms must be in [0, 100]")
        if self.table_material not in TABLE_MATERIALS:
            raise ValueError(f"table_material must be one of {TABLE_MATERIALS}")
        if self.wall_material not in WALL_MATERIALS:
            raise ValueError(f"wall_material must be one of {WALL_MATERIALS}")
        if self.seed is not None and not 0 <= self.seed < 2**63:
            raise ValueError("seed must be a non-negative integer")

    @property
    def is_default(self) -> bool:
        return self == Photometric()

    def changed(self) -> dict[str, Any]:
        """The options that differ from the defaults (what ground_truth.json records)."""
        default = Photometric()
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if getattr(self, f.name) != getattr(default, f.name)
        }


def white_balance_gains(
    rng: np.random.Generator, n: int, amplitude: float, fps: float
) -> npt.NDArray[np.float64]:
    """(n, 3) per-frame RGB gains: slow seeded drift of each channel within about +-amplitude
    (the green channel drifts least, as auto white balance mostly trades red against blue)."""
    t = np.arange(n) / fps
    out = np.zeros((n, 3))
    for c, weight in enumerate((1.0, 0.35, 1.0)):
        for _ in range(2):
            out[:, c] += (
                weight
                * amplitude
                / 2
                * np.sin(2 * math.pi * rng.uniform(0.05, 0.4) * t + rng.uniform(0, 2 * math.pi))
            )
    return np.exp(out)


def add_sensor_noise(
    img: npt.NDArray[np.float64], sigma: float, rng: np.random.Generator
) -> npt.NDArray[np.float64]:
    """Shot noise (variance proportional to the signal, 0.1 * sigma per level) plus Gaussian
    read noise of `sigma` 8-bit levels."""
    shot = rng.standard_normal(img.shape) * np.sqrt(np.maximum(img, 0.0) * 0.1 * sigma)
    return img + shot + rng.standard_normal(img.shape) * sigma


def jpeg_round_trip(rgb: npt.NDArray[np.uint8], quality: int) -> npt.NDArray[np.uint8]:
    """The image after JPEG encoding at `quality` (4:2:0 chroma, as cameras do) and decoding."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(rgb).save(buffer, format="JPEG", quality=quality, subsampling=2)
    buffer.seek(0)
    with Image.open(buffer) as decoded:
        return np.asarray(decoded.convert("RGB"))

"""The seeded hand-held orbit a person films a workspace with, and the phone-like intrinsics of
that camera."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from services.core.camera import Matrix4, look_at
from services.core.manifest import Intrinsics


def phone_intrinsics(rng: np.random.Generator, width: int, height: int) -> Intrinsics:
    """A phone-like camera (about 60-66 degrees horizontal field of view, square pixels, the
    principal point a few pixels off centre) for a (width, height) video."""
    fx = float(width * rng.uniform(0.78, 0.88))
    return Intrinsics(
        width=width,
        height=height,
        fx=round(fx, 3),
        fy=round(fx * (1 + rng.uniform(-0.002, 0.002)), 3),
        cx=round((width - 1) / 2 + rng.uniform(-0.01, 0.01) * width, 3),
        cy=round((height - 1) / 2 + rng.uniform(-0.01, 0.01) * height, 3),
    )


@dataclass(frozen=True)
class _Wobble:
    """Sum of a few sinusoids: smooth, bounded, seeded."""

    amplitudes: npt.NDArray[np.float64]  # (K, D)
    frequencies_hz: npt.NDArray[np.float64]  # (K, D)
    phases: npt.NDArray[np.float64]  # (K, D)

    @staticmethod
    def draw(rng: np.random.Generator, dims: int, amplitude: float, f_lo: float, f_hi: float):
        k = 3
        return _Wobble(
            amplitudes=amplitude * rng.uniform(0.4, 1.0, (k, dims)) / k,
            frequencies_hz=rng.uniform(f_lo, f_hi, (k, dims)),
            phases=rng.uniform(0, 2 * math.pi, (k, dims)),
        )

    def __call__(self, t: float) -> npt.NDArray[np.float64]:
        return (self.amplitudes * np.sin(2 * math.pi * self.frequencies_hz * t + self.phases)).sum(
            0
        )


@dataclass(frozen=True)
class HandHeldOrbit:
    """A person walking an arc around the workspace with a phone: azimuth sweeps `arc_rad`
    around `centre` with eased start and stop, distance and elevation drift slowly, and the
    hand adds slow sway and faster tremor to the position, aim and roll. Robot base frame,
    meters; `pose_at(t)` gives camera-to-base (OpenCV axes) at t seconds."""

    centre: tuple[float, float, float]
    aim: tuple[float, float, float]
    duration_s: float
    azimuth_start_rad: float
    arc_rad: float
    distance_m: tuple[float, float]
    elevation_rad: tuple[float, float]
    distance_wobble: _Wobble
    elevation_wobble: _Wobble
    sway: _Wobble
    tremor: _Wobble
    aim_wobble: _Wobble
    roll_wobble: _Wobble

    @staticmethod
    def draw(
        rng: np.random.Generator,
        *,
        centre,
        aim,
        duration_s: float,
        facing_rad: float = 0.0,
        distance_m: tuple[float, float] = (0.9, 1.4),
    ) -> HandHeldOrbit:
        """A seeded orbit of 240-300 degrees centred on the direction `facing_rad` (radians,
        about +z from +x of the frame) at 3-D distances within `distance_m` of `centre`."""
        arc = math.radians(rng.uniform(240, 300))
        direction = 1.0 if rng.random() < 0.5 else -1.0
        middle = facing_rad + math.radians(rng.uniform(-15, 15))
        return HandHeldOrbit(
            centre=tuple(float(v) for v in centre),
            aim=tuple(float(v) for v in aim),
            duration_s=duration_s,
            azimuth_start_rad=middle - direction * arc / 2,
            arc_rad=direction * arc,
            distance_m=distance_m,
            elevation_rad=(math.radians(24), math.radians(46)),
            distance_wobble=_Wobble.draw(rng, 1, 1.0, 0.05, 0.25),
            elevation_wobble=_Wobble.draw(rng, 1, 1.0, 0.05, 0.3),
            sway=_Wobble.draw(rng, 3, 0.02, 0.2, 0.8),
            tremor=_Wobble.draw(rng, 3, 0.003, 2.0, 6.0),
            aim_wobble=_Wobble.draw(rng, 3, 0.04, 0.1, 0.6),
            roll_wobble=_Wobble.draw(rng, 1, math.radians(4), 0.1, 0.7),
        )

    def pose_at(self, t: float) -> Matrix4:
        s = min(max(t / self.duration_s, 0.0), 1.0)
        eased = 0.75 * s + 0.25 * (0.5 - 0.5 * math.cos(math.pi * s))
        azimuth = self.azimuth_start_rad + self.arc_rad * eased
        d_lo, d_hi = self.distance_m
        e_lo, e_hi = self.elevation_rad
        # The wobbles are sums of sinusoids bounded by about 1; map to the ranges smoothly.
        distance = d_lo + (d_hi - d_lo) * (0.5 + 0.5 * math.tanh(1.5 * self.distance_wobble(t)[0]))
        elevation = e_lo + (e_hi - e_lo) * (
            0.5 + 0.5 * math.tanh(1.5 * self.elevation_wobble(t)[0])
        )
        c = np.asarray(self.centre)
        offset = distance * np.array(
            [
                math.cos(elevation) * math.cos(azimuth),
                math.cos(elevation) * math.sin(azimuth),
                math.sin(elevation),
            ]
        )
        eye = c + offset + self.sway(t) + self.tremor(t)
        target = np.asarray(self.aim) + self.aim_wobble(t)
        return look_at(eye, target, roll_rad=float(self.roll_wobble(t)[0]))

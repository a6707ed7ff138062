"""Time parameterisation of joint paths under constant per-joint velocity and acceleration
bounds: toppra (time-optimal along the path), falling back to a trapezoidal profile per
straight segment that stops at every corner. Radians, seconds."""

from __future__ import annotations

from dataclasses import dataclass
from itertools import pairwise

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]
_TOLERANCE = 1.001  # relative slack allowed when verifying a trajectory against its bounds


@dataclass(frozen=True)
class Trajectory:
    """Samples every dt: t (T,) seconds from 0, q (T, n) rad, qd (T, n) rad/s,
    qdd (T, n) rad/s^2; method: "toppra" or "trapezoidal". The last sample is the goal."""

    t: Array
    q: Array
    qd: Array
    qdd: Array
    method: str

    @property
    def duration_s(self) -> float:
        return float(self.t[-1])


def time_parameterize(
    path: npt.ArrayLike,
    velocity_limits: npt.ArrayLike,
    acceleration_limits: npt.ArrayLike,
    *,
    dt: float,
) -> Trajectory:
    """A trajectory through the (K, n) waypoints `path` (radians) starting and ending at rest,
    with |qd| <= velocity_limits (rad/s) and |qdd| <= acceleration_limits (rad/s^2) per joint,
    sampled every dt seconds. Tries toppra on a spline through the waypoints (dense paths
    keep it close to the polyline) and keeps the first result that passes verification;
    else the trapezoidal fallback, which follows the polyline exactly."""
    path = _drop_duplicates(np.asarray(path, dtype=np.float64))
    v = np.asarray(velocity_limits, dtype=np.float64)
    a = np.asarray(acceleration_limits, dtype=np.float64)
    if path.ndim != 2 or path.shape[1] != v.shape[0] or a.shape != v.shape:
        raise ValueError("path must be (K, n) with n velocity and acceleration limits")
    if np.any(v <= 0) or np.any(a <= 0) or dt <= 0:
        raise ValueError("limits and dt must be positive")
    if len(path) == 1:
        zeros = np.zeros_like(path)
        return Trajectory(np.zeros(1), path.copy(), zeros, zeros.copy(), "trapezoidal")
    for scale in (1.0, 0.95, 0.8):
        traj = _toppra(path, v * scale, a * scale, dt)
        if traj is not None and respects_limits(traj, v, a):
            return traj
    return _trapezoidal(path, v, a, dt)


def respects_limits(traj: Trajectory, velocity_limits: Array, acceleration_limits: Array) -> bool:
    """Whether every sample keeps |qd| and |qdd| within the limits (0.1 % slack)."""
    return bool(
        np.all(np.abs(traj.qd) <= np.asarray(velocity_limits) * _TOLERANCE)
        and np.all(np.abs(traj.qdd) <= np.asarray(acceleration_limits) * _TOLERANCE)
    )


def _toppra(path: Array, v: Array, a: Array, dt: float) -> Trajectory | None:
    try:
        import toppra
        import toppra.algorithm as algo
        import toppra.constraint as constraint

        toppra.setup_logging("WARNING")
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))])
        geometric = toppra.SplineInterpolator(s / s[-1], path)
        constraints = [
            constraint.JointVelocityConstraint(np.stack([-v, v], axis=1)),
            constraint.JointAccelerationConstraint(np.stack([-a, a], axis=1)),
        ]
        gridpoints = np.linspace(0.0, 1.0, max(100, 2 * len(path)))
        instance = algo.TOPPRA(
            constraints, geometric, gridpoints=gridpoints, parametrizer="ParametrizeConstAccel"
        )
        timed = instance.compute_trajectory(0.0, 0.0)
        if timed is None:
            return None
        duration = float(timed.duration)
        t = _sample_times(duration, dt)
        q = np.asarray(timed(t))
        q[-1] = path[-1]
        qd, qdd = np.asarray(timed(t, 1)), np.asarray(timed(t, 2))
        qd[-1] = 0.0
    except Exception:  # toppra's failures are many and untyped; the fallback always works
        return None
    return Trajectory(t, q, qd, qdd, "toppra")


def _trapezoidal(path: Array, v: Array, a: Array, dt: float) -> Trajectory:
    corners = _corners(path)
    pieces = []  # (start time, q0, delta, vs, as, duration) per segment in path parameter s
    t_start = 0.0
    for q0, q1 in pairwise(corners):
        delta = q1 - q0
        d = np.abs(delta)
        moving = d > 0
        vs = float(np.min(v[moving] / d[moving]))  # peak of ds/dt with s in [0, 1]
        acc = float(np.min(a[moving] / d[moving]))
        if vs * vs / acc >= 1.0:  # triangular: never reaches vs
            vs = float(np.sqrt(acc))
        duration = vs / acc + 1.0 / vs
        pieces.append((t_start, q0, delta, vs, acc, duration))
        t_start += duration
    t = _sample_times(t_start, dt)
    q = np.empty((len(t), path.shape[1]))
    qd, qdd = np.zeros_like(q), np.zeros_like(q)
    starts = np.array([pc[0] for pc in pieces])
    for k, tk in enumerate(t):
        i = min(int(np.searchsorted(starts, tk, side="right")) - 1, len(pieces) - 1)
        t0, q0, delta, vs, acc, duration = pieces[i]
        s, sd, sdd = _unit_trapezoid(min(tk - t0, duration), vs, acc, duration)
        q[k], qd[k], qdd[k] = q0 + s * delta, sd * delta, sdd * delta
    q[-1], qd[-1] = corners[-1], 0.0
    return Trajectory(t, q, qd, qdd, "trapezoidal")


def _unit_trapezoid(tau: float, vs: float, acc: float, duration: float) -> tuple[float, ...]:
    t_acc = vs / acc
    if tau < t_acc:
        return 0.5 * acc * tau * tau, acc * tau, acc
    if tau <= duration - t_acc:
        return 0.5 * acc * t_acc * t_acc + vs * (tau - t_acc), vs, 0.0
    rest = max(duration - tau, 0.0)
    return 1.0 - 0.5 * acc * rest * rest, acc * rest, -acc


def _corners(path: Array) -> Array:
    """The waypoints where the polyline changes direction (and its ends)."""
    keep = [0]
    for i in range(1, len(path) - 1):
        d0 = path[i] - path[keep[-1]]
        d1 = path[i + 1] - path[i]
        cos = d0 @ d1 / (np.linalg.norm(d0) * np.linalg.norm(d1))
        if cos < 1.0 - 1e-9:
            keep.append(i)
    keep.append(len(path) - 1)
    return path[keep]


def _sample_times(duration: float, dt: float) -> Array:
    t = np.arange(0.0, duration, dt)
    return np.append(t, duration) if duration - t[-1] > 1e-9 else t


def _drop_duplicates(path: Array) -> Array:
    if path.ndim != 2 or len(path) == 0:
        return path
    keep = np.concatenate([[True], np.any(np.abs(np.diff(path, axis=0)) > 1e-12, axis=1)])
    return path[keep]


__all__ = ["Trajectory", "respects_limits", "time_parameterize"]

"""Keypoints -> timed trajectories: piecewise cubic Bézier with continuous tangents, timed by a speed profile.

The vehicle executor trains on references made by exactly these functions, so it learns the same
infeasibilities (kinks at keypoints, curvature spikes, speed steps) that the planner produces.
"""

from __future__ import annotations

import numpy as np

from .. import geometry as geo
from ..schema import Trajectory

# m/s^2: the lateral acceleration at which the planner times vehicles through curves
VEHICLE_LATERAL_ACCEL = 2.5


def bezier_path(keypoints, headings=None, step: float = 0.25, handle: float = 1.0 / 3.0) -> np.ndarray:
    """Dense path through keypoints, one cubic Bézier per pair with C1 tangents.

    Tangent directions come from `headings` where given (NaN = free), else from Catmull-Rom
    differences; handle lengths are `handle` x the chord, so every segment bends only as much as its
    neighbours ask for.
    """
    k = geo.as_polyline(keypoints)
    if len(k) < 2:
        return k.copy()
    n = len(k)
    tang = np.zeros_like(k)
    tang[0] = k[1] - k[0]
    tang[-1] = k[-1] - k[-2]
    if n > 2:
        tang[1:-1] = k[2:] - k[:-2]
    tang /= np.maximum(np.linalg.norm(tang, axis=1, keepdims=True), 1e-9)
    if headings is not None:
        h = np.asarray(headings, dtype=np.float64).reshape(-1)
        if len(h) != len(np.asarray(keypoints).reshape(-1, 2)):
            raise ValueError("headings must have one entry per keypoint")
        h = h[: n] if len(h) >= n else np.concatenate([h, np.full(n - len(h), np.nan)])
        given = np.isfinite(h)
        tang[given] = np.stack([np.cos(h[given]), np.sin(h[given])], axis=1)
    out = [k[:1]]
    for i in range(n - 1):
        p0, p3 = k[i], k[i + 1]
        chord = float(np.linalg.norm(p3 - p0))
        p1 = p0 + tang[i] * chord * handle
        p2 = p3 - tang[i + 1] * chord * handle
        m = max(2, int(np.ceil(chord / step)) + 1)
        u = np.linspace(0.0, 1.0, m)[1:, None]
        seg = (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * p1 + 3 * (1 - u) * u**2 * p2 + u**3 * p3
        out.append(seg)
    return geo.as_polyline(np.concatenate(out))


def speed_profile(
    path_length: float,
    v0: float,
    v_target: float,
    duration: float,
    dt: float = 0.1,
    accel: float = 2.0,
    decel: float = 3.0,
    stop_at_end: bool = False,
    v_cap: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc length s(t) and speed v(t) over [0, duration]: ramp from v0 toward v_target at `accel`
    (or `decel` when slowing); with `stop_at_end`, brake so the actor stops at the path's end and
    stays there. Without it the actor also holds still if it runs out of path.

    `v_cap` = (s_grid, v_max) bounds the speed along the path (e.g. from curvature, see
    `curvature_cap`); it is made reachable by braking at `decel` before each limit."""
    n = int(round(duration / dt)) + 1
    t = np.arange(n) * dt
    s = np.zeros(n)
    v = np.zeros(n)
    v[0] = max(v0, 0.0)
    cap_s = cap_v = None
    if v_cap is not None:
        cap_s, cap_v = np.asarray(v_cap[0], float), np.asarray(v_cap[1], float).copy()
        for j in range(len(cap_v) - 2, -1, -1):  # braking room before every limit
            cap_v[j] = min(cap_v[j], np.sqrt(cap_v[j + 1] ** 2 + 2.0 * decel * (cap_s[j + 1] - cap_s[j])))
        v[0] = min(v[0], float(np.interp(0.0, cap_s, cap_v)))
    for i in range(1, n):
        remaining = path_length - s[i - 1]
        target = v_target
        if cap_s is not None:
            target = min(target, float(np.interp(s[i - 1] + v[i - 1] * dt, cap_s, cap_v)))
        if stop_at_end:
            # Fastest speed from which we can still stop within the remaining path.
            target = min(target, np.sqrt(max(2.0 * decel * max(remaining, 0.0), 0.0)))
        dv = target - v[i - 1]
        rate = accel if dv > 0 else decel
        vi = v[i - 1] + np.clip(dv, -rate * dt, rate * dt)
        vi = max(vi, 0.0)
        step = 0.5 * (v[i - 1] + vi) * dt
        if s[i - 1] + step >= path_length:
            step = max(path_length - s[i - 1], 0.0)
            vi = 0.0 if stop_at_end or step < 1e-9 else vi
        s[i] = s[i - 1] + step
        v[i] = vi
        if s[i] >= path_length - 1e-9:
            s[i:] = path_length
            v[i:] = 0.0
            break
    return t, s, v


def trajectory_along(path: np.ndarray, t: np.ndarray, s: np.ndarray, v: np.ndarray) -> Trajectory:
    """Sample a dense path at arc lengths s(t); heading from the path tangent (kept when stopped)."""
    cum = geo.arc_length(path)
    x = np.interp(s, cum, path[:, 0])
    y = np.interp(s, cum, path[:, 1])
    h_path = np.unwrap(geo.headings(path))
    heading = geo.wrap_angle(np.interp(s, cum, h_path))
    return Trajectory(t=t, x=x, y=y, heading=heading, speed=v)


def keypoints_to_trajectory(
    keypoints,
    v0: float,
    v_target: float,
    duration: float,
    dt: float = 0.1,
    headings=None,
    stop_at_end: bool = False,
    accel: float = 2.0,
    decel: float = 3.0,
    lateral_accel: float | None = None,
) -> Trajectory:
    """The planner's interpolation: Bézier through keypoints, timed by `speed_profile`, sampled at dt.

    With `lateral_accel` (m/s^2) the speed is also capped by the path curvature, v <= sqrt(a / kappa),
    so turns are taken at a speed a vehicle can follow."""
    k = geo.as_polyline(keypoints)
    if len(k) < 2 or (v0 <= 0 and v_target <= 0):
        return static_trajectory(keypoints, duration, dt, headings)
    path = bezier_path(k, headings)
    cap = curvature_cap(path, lateral_accel) if lateral_accel else None
    t, s, v = speed_profile(geo.length(path), v0, v_target, duration, dt, accel, decel, stop_at_end, v_cap=cap)
    return trajectory_along(path, t, s, v)


def curvature_cap(path: np.ndarray, lateral_accel: float, v_min: float = 1.5, window: float = 2.0):
    """(s, v_max) along a dense path from its curvature, smoothed over `window` metres."""
    p = geo.resample(geo.as_polyline(path), step=0.5)
    s = geo.arc_length(p)
    kappa = np.abs(geo.curvature(p))
    w = max(int(window / 0.5), 1)
    if len(kappa) > 2 * w:
        kappa = np.convolve(kappa, np.ones(2 * w + 1) / (2 * w + 1), mode="same")
    v_max = np.sqrt(lateral_accel / np.maximum(kappa, 1e-6))
    return s, np.maximum(v_max, v_min)


def static_trajectory(keypoints, duration: float, dt: float = 0.1, headings=None) -> Trajectory:
    """A parked or standing actor: position of the first keypoint, heading toward the second."""
    k = np.asarray(keypoints, dtype=np.float64).reshape(-1, 2)
    if headings is not None and np.isfinite(np.asarray(headings, dtype=float).reshape(-1)[0]):
        h = float(np.asarray(headings, dtype=float).reshape(-1)[0])
    elif len(k) >= 2 and np.linalg.norm(k[1] - k[0]) > 1e-9:
        h = float(np.arctan2(k[1, 1] - k[0, 1], k[1, 0] - k[0, 0]))
    else:
        h = 0.0
    n = int(round(duration / dt)) + 1
    t = np.arange(n) * dt
    return Trajectory(t=t, x=np.full(n, k[0, 0]), y=np.full(n, k[0, 1]), heading=np.full(n, h), speed=np.zeros(n))


def retime(traj: Trajectory, path_s: np.ndarray, new_s: np.ndarray) -> Trajectory:
    """Resample a trajectory at different arc lengths over the same times (used by collision re-timing)."""
    x = np.interp(new_s, path_s, traj.x)
    y = np.interp(new_s, path_s, traj.y)
    h = geo.wrap_angle(np.interp(new_s, path_s, np.unwrap(traj.heading)))
    v = np.gradient(new_s, traj.t) if len(traj.t) > 1 else np.zeros_like(new_s)
    return Trajectory(t=traj.t.copy(), x=x, y=y, heading=h, speed=np.maximum(v, 0.0))

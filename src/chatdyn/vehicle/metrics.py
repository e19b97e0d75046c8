"""Feasibility of executed or planned tracks, judged from positions, headings and speeds alone
(so a plan and any tracker's output are measured the same way)."""

from __future__ import annotations

import numpy as np


def feasibility(x, y, heading, speed, dt=0.1):
    """Curvature, lateral acceleration and heading-vs-velocity slip of tracks (batch, frames) at dt:
    maxima, 99th percentiles and the per-step arrays (`ok` marks steps judged: moving >= 2 m/s)."""
    x, y, heading, speed = (np.asarray(a, np.float64) for a in (x, y, heading, speed))
    dx, dy = np.diff(x, axis=1), np.diff(y, axis=1)
    ds = np.hypot(dx, dy)
    moving = ds > 0.2  # below 2 m/s the direction of motion is too noisy to judge
    course = np.unwrap(np.arctan2(dy, dx), axis=1)
    dcourse = np.diff(course, axis=1)
    ds_mid = 0.5 * (ds[:, 1:] + ds[:, :-1])
    ok = moving[:, 1:] & moving[:, :-1]
    kappa = np.where(ok, np.abs(dcourse) / np.maximum(ds_mid, 1e-6), 0.0)
    v_mid = 0.5 * (speed[:, 1:-1] + speed[:, 2:])
    lat = np.where(ok, v_mid * np.abs(dcourse) / dt, 0.0)
    slip = np.where(moving, np.abs((heading[:, 1:] - np.arctan2(dy, dx) + np.pi) % (2 * np.pi) - np.pi), 0.0)
    return {"max_curvature": float(np.max(kappa)), "p99_curvature": float(np.percentile(kappa[ok], 99)),
            "max_lat_accel": float(np.max(lat)), "p99_lat_accel": float(np.percentile(lat[ok], 99)),
            "max_slip": float(np.max(slip)), "curv": kappa, "lat": lat, "ok": ok}

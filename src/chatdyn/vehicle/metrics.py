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


def plan_grip_demand(x, y, heading, speed, smooth: int = 2) -> float:
    """Peak lateral acceleration (m/s^2) one planned track asks for: v^2 x path curvature, the
    curvature from the plan's own headings over its arc length, averaged over +-`smooth` steps. A
    plan's headings are its path tangents, so noise on its positions does not count as demand."""
    x, y, heading, speed = (np.asarray(a, np.float64).reshape(-1) for a in (x, y, heading, speed))
    if len(x) < 3:
        return 0.0
    seg = np.hypot(np.diff(x), np.diff(y))
    moving = seg > 0.05  # below 0.5 m/s a step's heading change says nothing about grip
    kappa = np.where(moving, np.abs(np.diff(np.unwrap(heading))) / np.maximum(seg, 0.05), 0.0)
    if smooth and len(kappa) > 2 * smooth:
        kappa = np.convolve(kappa, np.ones(2 * smooth + 1) / (2 * smooth + 1), mode="same")
    return float(np.max(speed[1:] ** 2 * kappa))

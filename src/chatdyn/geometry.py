"""Polyline geometry shared by every layer (numpy, map frame, metres, radians CCW from +x)."""

from __future__ import annotations

import math

import numpy as np


def as_polyline(points) -> np.ndarray:
    """(N, 2) float64 array; drops consecutive duplicates so tangents stay defined."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if len(p) > 1:
        keep = np.ones(len(p), dtype=bool)
        keep[1:] = np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-9
        p = p[keep]
    return p


def arc_length(p: np.ndarray) -> np.ndarray:
    """Cumulative arc length, s[0] = 0."""
    if len(p) < 2:
        return np.zeros(len(p))
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def length(p: np.ndarray) -> float:
    return float(arc_length(p)[-1]) if len(p) else 0.0


def headings(p: np.ndarray) -> np.ndarray:
    """Heading at every vertex (segment direction, last vertex repeats the last segment)."""
    if len(p) < 2:
        return np.zeros(len(p))
    d = np.diff(p, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.concatenate([h, h[-1:]])


def wrap_angle(a):
    """Angle(s) wrapped to [-pi, pi); a Python float for a scalar (the planner wraps ~50 k per scene)."""
    if isinstance(a, (float, int)):
        return (a + math.pi) % (2 * math.pi) - math.pi
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def resample(p: np.ndarray, step: float = 1.0, n: int | None = None) -> np.ndarray:
    """Resample a polyline at equal arc-length spacing (or to exactly n points)."""
    s = arc_length(p)
    total = s[-1] if len(s) else 0.0
    if len(p) < 2 or total <= 0:
        return p.copy()
    if n is None:
        n = max(2, int(np.ceil(total / step)) + 1)
    t = np.linspace(0.0, total, n)
    return np.stack([np.interp(t, s, p[:, 0]), np.interp(t, s, p[:, 1])], axis=1)


def point_at(p: np.ndarray, s_query: float, s_cum: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Position and heading at arc length s (clamped to the polyline); s_cum: arc_length(p) if known."""
    s = arc_length(p) if s_cum is None else s_cum
    sq = min(max(float(s_query), 0.0), float(s[-1]))
    i = min(max(int(np.searchsorted(s, sq, side="right")) - 1, 0), len(p) - 2)
    seg = p[i + 1] - p[i]
    seg_len = max(s[i + 1] - s[i], 1e-12)
    xy = p[i] + seg * (sq - s[i]) / seg_len
    return xy, math.atan2(seg[1], seg[0])


def project(p: np.ndarray, xy) -> tuple[float, float, float]:
    """Frenet coordinates of point xy on polyline p: (s, d, distance).

    d > 0 means the point lies to the left of the direction of travel.
    Beyond the ends the first/last segment is extended, so s can be < 0 or > length.
    """
    xy = np.asarray(xy, dtype=np.float64)
    a, b = p[:-1], p[1:]
    ab = b - a
    seg_len2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18)
    t = np.einsum("ij,ij->i", xy - a, ab) / seg_len2
    n = len(ab)
    t_clamped = np.clip(t, 0.0, 1.0)
    # Allow extrapolation on the first and last segment only.
    t_clamped[0] = min(t[0], 1.0) if n else 0.0
    t_clamped[-1] = max(t[-1], 0.0) if n > 1 else t[-1]
    if n == 1:
        t_clamped[0] = t[0]
    foot = a + ab * t_clamped[:, None]
    dist = np.linalg.norm(xy - foot, axis=1)
    i = int(np.argmin(dist))
    s_cum = arc_length(p)
    s = s_cum[i] + t_clamped[i] * np.sqrt(seg_len2[i])
    cross = ab[i, 0] * (xy[1] - a[i, 1]) - ab[i, 1] * (xy[0] - a[i, 0])
    d = float(np.sign(cross) * dist[i])
    return float(s), d, float(dist[i])


def distance(p: np.ndarray, xy) -> float:
    """Distance from point xy to polyline p (segments only, no extrapolation)."""
    xy = np.asarray(xy, dtype=np.float64)
    a, ab = p[:-1], np.diff(p, axis=0)
    t = np.clip(np.einsum("ij,ij->i", xy - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18), 0, 1)
    return float(np.min(np.linalg.norm(a + ab * t[:, None] - xy, axis=1)))


def from_frenet(p: np.ndarray, s: float, d: float, s_cum: np.ndarray | None = None) -> tuple[np.ndarray, float]:
    """Inverse of `project`: map (s, d) on polyline p to (xy, heading); s_cum: arc_length(p) if known
    (the planner calls this ~50 k times per scene on a map's fixed centerlines)."""
    s_cum = arc_length(p) if s_cum is None else s_cum
    total = float(s_cum[-1]) if len(s_cum) else 0.0
    if s < 0 or s > total:  # extrapolate along the end segment
        end = 0.0 if s < 0 else total
        xy0, h = point_at(p, end, s_cum)
        xy0 = xy0 + (s - end) * np.array([math.cos(h), math.sin(h)])
    else:
        xy0, h = point_at(p, s, s_cum)
    return xy0 + d * np.array([-math.sin(h), math.cos(h)]), h


def offset(p: np.ndarray, d) -> np.ndarray:
    """Polyline offset by d (scalar or per-vertex) to the left, using vertex normals."""
    if len(p) < 2:
        return p.copy()
    t = np.gradient(p, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    normal = np.stack([-t[:, 1], t[:, 0]], axis=1)
    return p + normal * np.asarray(d, dtype=np.float64).reshape(-1, 1)


def mid_polyline(left: np.ndarray, right: np.ndarray, n: int | None = None) -> np.ndarray:
    """Centerline between two boundaries drawn in the same direction."""
    if n is None:
        n = max(len(left), len(right), 2)
    lr = resample(left, n=n)
    rr = resample(right, n=n)
    return 0.5 * (lr + rr)


def curvature(p: np.ndarray) -> np.ndarray:
    """Signed curvature at every vertex (finite differences over arc length)."""
    if len(p) < 3:
        return np.zeros(len(p))
    dx, dy = np.gradient(p[:, 0]), np.gradient(p[:, 1])
    ddx, ddy = np.gradient(dx), np.gradient(dy)
    return (dx * ddy - dy * ddx) / np.maximum((dx * dx + dy * dy) ** 1.5, 1e-12)

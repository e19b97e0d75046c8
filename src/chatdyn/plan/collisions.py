"""Pairwise collision detection over time, and resolution by re-timing.

Vehicles are oriented boxes (length x width at the trajectory pose), pedestrians discs. Two actors
collide at a time step when their shapes overlap (plus a small margin). A collision is resolved by
re-timing one of the two along its own path: its speed is blended with a slowed copy,
v'(t) = v(t) * (1 - (1 - beta) * w(t)), where w is a smooth bump (ramp up before the collision, hold,
ramp down), so the actor eases off, waits or creeps, and then carries on. The least intrusive blend
that clears the pair without adding collisions wins; what cannot be cleared is reported.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from ..schema import Trajectory
from . import curves

PEDESTRIAN_RADIUS = 0.3  # m
MARGIN = 0.15  # m added to every shape when testing overlap


@dataclass
class Body:
    id: str
    kind: str  # vehicle | pedestrian
    length: float
    width: float
    traj: Trajectory
    movable: bool = True  # static actors are never re-timed


@dataclass(frozen=True)
class Collision:
    a: str
    b: str
    t_first: float
    t_last: float

    def to_dict(self) -> dict:
        return {"actors": [self.a, self.b], "t_first": round(self.t_first, 2), "t_last": round(self.t_last, 2)}


def overlap(a: Body, b: Body, margin: float = MARGIN) -> np.ndarray:
    """Per time step: do the two shapes overlap (within margin)?"""
    n = min(len(a.traj), len(b.traj))
    ca = np.stack([a.traj.x[:n], a.traj.y[:n]], 1)
    cb = np.stack([b.traj.x[:n], b.traj.y[:n]], 1)
    if a.kind == "pedestrian" and b.kind == "pedestrian":
        return np.linalg.norm(ca - cb, axis=1) < 2 * PEDESTRIAN_RADIUS + margin
    if a.kind == "pedestrian" or b.kind == "pedestrian":
        box, disc = (b, a) if a.kind == "pedestrian" else (a, b)
        cbx = cb if box is b else ca
        cdc = ca if disc is a else cb
        h = box.traj.heading[:n]
        rel = cdc - cbx
        c, s = np.cos(h), np.sin(h)
        local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1]], 1)
        half = np.array([box.length / 2, box.width / 2])
        q = np.clip(local, -half, half)
        return np.linalg.norm(local - q, axis=1) < PEDESTRIAN_RADIUS + margin
    return _boxes_overlap(ca, a.traj.heading[:n], a.length, a.width, cb, b.traj.heading[:n], b.length, b.width, margin)


def _boxes_overlap(c1, h1, l1, w1, c2, h2, l2, w2, margin) -> np.ndarray:
    """Separating-axis test for two oriented rectangles at every time step."""
    u1 = np.stack([np.cos(h1), np.sin(h1)], 1)
    v1 = np.stack([-np.sin(h1), np.cos(h1)], 1)
    u2 = np.stack([np.cos(h2), np.sin(h2)], 1)
    v2 = np.stack([-np.sin(h2), np.cos(h2)], 1)
    d = c2 - c1
    sep = np.zeros(len(c1), dtype=bool)
    for ax in (u1, v1, u2, v2):
        r1 = np.abs(np.sum(ax * u1, 1)) * l1 / 2 + np.abs(np.sum(ax * v1, 1)) * w1 / 2
        r2 = np.abs(np.sum(ax * u2, 1)) * l2 / 2 + np.abs(np.sum(ax * v2, 1)) * w2 / 2
        sep |= np.abs(np.sum(ax * d, 1)) > r1 + r2 + margin
    return ~sep


def _bbox_far(a: Body, b: Body, pad: float = 1.0) -> bool:
    """Cheap rejection: the two sweeps' bounding boxes never come close."""
    ra = max(a.length, a.width) / 2 + pad
    rb = max(b.length, b.width) / 2 + pad
    return (a.traj.x.max() + ra < b.traj.x.min() - rb or b.traj.x.max() + rb < a.traj.x.min() - ra or
            a.traj.y.max() + ra < b.traj.y.min() - rb or b.traj.y.max() + rb < a.traj.y.min() - ra)


def pair_collision(a: Body, b: Body, margin: float = MARGIN) -> Collision | None:
    if _bbox_far(a, b, pad=margin):
        return None
    hit = overlap(a, b, margin)
    if not hit.any():
        return None
    idx = np.flatnonzero(hit)
    t = a.traj.t
    return Collision(a.id, b.id, float(t[idx[0]]), float(t[idx[-1]]))


def detect(bodies: list[Body], exempt: set[frozenset] = frozenset(), margin: float = MARGIN) -> list[Collision]:
    """Every colliding pair (not exempted: pedestrians meant to touch), earliest first."""
    out = []
    for a, b in itertools.combinations(bodies, 2):
        if frozenset((a.id, b.id)) in exempt:
            continue
        c = pair_collision(a, b, margin)
        if c is not None:
            out.append(c)
    out.sort(key=lambda c: (c.t_first, c.a, c.b))
    return out


# ------------------------------------------------------------------------------------- re-timing

def _smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def blend_weight(t: np.ndarray, t_on: float, t_off: float, ramp: float) -> np.ndarray:
    """Smooth bump: 0 before t_on - ramp, 1 from t_on to t_off, back to 0 by t_off + ramp."""
    ramp = max(ramp, 1e-3)
    up = _smoothstep((t - (t_on - ramp)) / ramp)
    down = 1.0 - _smoothstep((t - t_off) / ramp) if np.isfinite(t_off) else 1.0
    return up * down


def slow_blend(traj: Trajectory, t_on: float, t_off: float, beta: float, ramp: float = 1.5) -> Trajectory:
    """Blend the planned speed with a slowed one (factor beta) under a smooth weight; same path."""
    xy = traj.xy
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    path_s = np.concatenate([[0.0], np.cumsum(seg)])
    dt = np.diff(traj.t)
    if len(dt) == 0:
        return traj
    v_step = seg / np.maximum(dt, 1e-9)
    t_mid = 0.5 * (traj.t[1:] + traj.t[:-1])
    w = blend_weight(t_mid, t_on, t_off, ramp)
    v_new = v_step * (1.0 - (1.0 - beta) * w)
    new_s = np.concatenate([[0.0], np.cumsum(v_new * dt)])
    # Stops repeat stations; a tiny ramp keeps the reference strictly increasing for interpolation.
    strict_s = path_s + np.arange(len(path_s)) * 1e-9
    return curves.retime(traj, strict_s, np.minimum(new_s, strict_s[-1]))


# Candidate blends, least intrusive first: (seconds held slow, speed factor).
HOLDS = (1.0, 2.0, 3.5, 5.0, 8.0, np.inf)
BETAS = (0.5, 0.25, 0.0)
LEADS = (0.5, 1.5, 3.0, 5.0)  # 5 s: time to stop before a junction rather than in it


def _options(duration: float):
    opts = []
    for hold in HOLDS:
        for beta in BETAS:
            for lead in LEADS:
                cost = (1.0 - beta) * (min(hold, duration) + lead)
                opts.append((cost, hold, beta, lead))
    opts.sort()
    return opts


def retime_clear(body: Body, other: Body, others: list[Body], exempt: set[frozenset], margin: float = MARGIN,
                 clear_margin: float | None = None, wait_ok=None) -> Trajectory | None:
    """The least intrusive slowed version of `body` that no longer meets `other` (within
    clear_margin, default margin) and meets no more of `others` than before; None if none works.
    `wait_ok(body, traj) -> bool` (optional) says where it may wait: the least intrusive version
    that passes it is preferred (a car waits before the junction, not in it), else the least
    intrusive one."""
    cm = margin if clear_margin is None else clear_margin
    first = pair_collision(body, other, cm)
    if first is None:
        return body.traj
    t_c = first.t_first
    if t_c < 0.3:
        return None
    before = _count(body.traj, body, others, exempt, margin)
    duration = float(body.traj.t[-1])
    first_ok = None
    for _, hold, beta, lead in _options(duration):
        t_on = max(t_c - lead, 0.2)
        ramp = min(2.5, t_on)  # brake over up to 2.5 s (about 3-5 m/s^2 from town speed)
        cand = slow_blend(body.traj, t_on, t_on + hold, beta, ramp)
        probe = Body(body.id, body.kind, body.length, body.width, cand, body.movable)
        if pair_collision(probe, other, cm) is not None:
            continue
        if _count(cand, body, others, exempt, margin) > before:
            continue
        if wait_ok is None or wait_ok(body, cand):
            return cand
        first_ok = first_ok if first_ok is not None else cand
    return first_ok


def _count(traj, body, others, exempt, margin) -> int:
    probe = Body(body.id, body.kind, body.length, body.width, traj, body.movable)
    n = 0
    for o in others:
        if o.id == body.id or frozenset((o.id, body.id)) in exempt:
            continue
        if pair_collision(probe, o, margin) is not None:
            n += 1
    return n


def resolve(bodies: list[Body], priority: dict[str, float], exempt: set[frozenset] = frozenset(),
            max_rounds: int | None = None, margin: float = MARGIN,
            wait_ok=None) -> tuple[list[Body], list[dict], list[Collision]]:
    """Re-time actors until no pair collides. `priority`: higher = yields first (planned later,
    depends on others); `wait_ok` as in retime_clear. Returns (bodies, log of re-timings,
    unresolved collisions)."""
    bodies = [Body(b.id, b.kind, b.length, b.width, b.traj, b.movable) for b in bodies]
    by_id = {b.id: b for b in bodies}
    log: list[dict] = []
    given_up: set[frozenset] = set()
    rounds = max_rounds if max_rounds is not None else 4 * max(len(bodies), 1)
    for _ in range(rounds):
        cols = [c for c in detect(bodies, exempt, margin) if frozenset((c.a, c.b)) not in given_up]
        if not cols:
            break
        c = cols[0]
        a, b = by_id[c.a], by_id[c.b]
        order = sorted([a, b], key=lambda x: (not x.movable, -priority.get(x.id, 0.0),
                                              x.kind == "pedestrian", x.id))
        done = False
        for who in order:
            if not who.movable:
                continue
            other = b if who is a else a
            new = retime_clear(who, other, bodies, exempt, margin, wait_ok=wait_ok)
            if new is not None:
                who.traj = new
                log.append({"actor": who.id, "for": other.id, "t": round(c.t_first, 2)})
                done = True
                break
        if not done:
            given_up.add(frozenset((c.a, c.b)))
    unresolved = detect(bodies, exempt, margin)
    return bodies, log, unresolved

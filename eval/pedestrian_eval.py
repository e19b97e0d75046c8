"""Evaluate pedestrian policies: path following, falls, and motion realism against the reference clips.

    python eval/pedestrian_eval.py --weights train/checkpoints/pedestrian/policy.msgpack \
        [--no-amp-weights W] [--direct-pd-weights W] --paths 256 --seconds 10 --out eval/results/pedestrian

Any weight file written by `train/train_pedestrian.py --export`, or a training checkpoint, works.

* Held-out paths: a fixed, seeded set (`--seed`, keys folded from a base never used in training) of
  random smooth paths from the training generator, `--seconds` long; a second set limited to
  1 m/s gives the low-speed columns.
* E_f: mean distance between the pelvis and the path point of the same time (the quantity the task
  reward exp(-2 |p_hat - p|) scores), over all frames and paths; E_path: mean distance from the
  pelvis to the nearest point of the path polyline. Fall rate: share of paths on which the head or
  pelvis dropped below the env's fall heights at any frame.
* Planner paths (`--plan-paths`): the pedestrian trajectories of offline plans of the planner
  evaluation's instructions (eval/plan_instructions.json, plan_heldout*.json, on their maps; training's
  plan pool uses other instructions), 30 Hz, cut or held to `--seconds`: the waits, crossings and
  kerb-side stops the executor meets in scenes. E_f, E_path and falls as above.
* FID / Div: hand-crafted kinetic features in the way PACER+ evaluates them (AIST++-style "kinetic"
  features): for each of the 15 bodies in 1 s windows, the mean horizontal and vertical kinetic
  energy per unit mass and the mean acceleration magnitude (45 numbers per window). Both sets are
  normalised with the reference windows' statistics; FID is the Frechet distance of Gaussian fits
  of the generated and reference windows; Div the mean distance between random pairs of generated
  windows. Generated windows end before a path's first fall (a body lying still has near-zero kinetic
  features, which the distance does not tell from walking; falls are counted apart); with no upright
  window (every path fell at its start) FID and Div are undefined. l-FID / l-Div: the same on the
  low-speed paths against reference windows whose mean root speed is below 1 m/s. The reference clips
  are the training library (walks, runs; clips shorter than one window are left out).
* FID by feature group: the same distance on each third of the features alone (which of them the
  gap comes from). Gait: cadence (steps/s) and step length in 3 s windows by their mean speed, against
  the clips' (gait_samples): a shuffling gait shows as many short steps.
* Foot contact (the physics' quality as a renderer sees it): a foot touches the floor when the lowest
  corner of its sole box is within 5 mm of it (the contacts' impedance width); foot sliding is the mean horizontal speed of that
  corner (the one lowest at the first of two frames) over frame pairs in which the foot touches in
  both, penetration the depth of the lowest corner below the floor over touching frames (mean and
  99th percentile). Rollout frames count until a path's first fall; the reference clips' feet are
  placed by MuJoCo forward kinematics of their poses, as a yardstick for sliding (kinematic clips
  hover over or dip into the floor by a few mm, so their penetration is no physics figure).
* Intervals (intervals): 95 % intervals of E_f (bootstrap over paths) and of the fall rate (Wilson), since
  a fall rate near the 2 % target on 1024 paths is a count of ~20.
* E_f's budget (error_budget): the share of the summed frame error on fallen paths (a fallen body stays
  down while its path goes on) and in the first 3 s of upright paths that start at 2 m/s or faster (the
  executor starts from walking frames of at most 1.84 m/s, so these begin behind), the upright paths'
  E_f after their first 3 s, and start-speed bins with both parts: what a better policy has to fix.
* Posture (posture_samples): per upright frame by root speed, the direction of travel against the pelvis
  heading, the lateral root velocity and the shoulders' abduction, against the clips' (every clip has its
  mirror there, so their signed means are 0): a lopsided gait shows as a signed offset. Fall contexts
  (fall_contexts): each fall by what its path asked in the second before it (start, speed change,
  turn, fast, walking), with path index and frame in the JSON to replay it.
* Along and across the path (track_split): E_f of upright frames split into the signed along-track error
  (behind or ahead of the timed point, and the lag in s it means) and the cross-track distance, by the path's
  own speed at the frame: a policy that trails its path and one that wanders off it look alike in E_f.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

FPS = 30.0
WINDOW = 30  # frames (1 s, about one gait cycle)
STRIDE = 10
LOW_SPEED = 1.0
CONTACT_HEIGHT = 0.005  # m: a sole corner this close to the floor touches it (the contacts' solimp width)
FEET = ("right_foot", "left_foot")
PAPER_EF = {"paper: ours": 0.124, "paper: PACER": 0.122, "paper: PACER+": 0.128}
SPEED_BINS = (0.0, 1.0, 1.5, 2.0, 2.5, float("inf"))  # m/s of a path's mean speed: where falls and lag come from
# E_f's budget (error_budget): paths by their start speed (env.start_speed), the start's share
# being its first START_S seconds; starts at FAST_START or above begin faster than the walking start frames
START_BINS = (0.0, 1.0, 2.0, 2.5, float("inf"))
START_S = 3.0
FAST_START = 2.0
# fall_contexts: what the path asked in the second before a fall, first match in this order
FALL_CONTEXTS = ("start", "speed change", "turn", "fast", "walking")
FALL_LOOKBACK = 30  # frames
FALL_HARD_ACCEL = 2.5  # m/s^2 of the path's speed change (the generator's limit is 3.75)
FALL_TURN_RATE = 90.0  # deg/s of the path's direction, where it moves faster than FALL_MOVING
FALL_MOVING = 0.2  # m/s
FALL_ROWS = 64  # falls listed one by one in the JSON (a baseline that always falls would list every path)
GAIT_WINDOW = 90  # frames (3 s: several steps) of a cadence sample
GAIT_MIN_SPEED = 0.3  # m/s: slower windows have no gait to count
STEP_HYSTERESIS = 0.03  # m: the fore-aft gap between the feet must pass +-3 cm for a step to count
GAIT_BINS = (0.3, 1.0, 1.5, 2.5, float("inf"))
POSTURE_BINS = (0.3, 1.0, 1.5, 2.0, 2.5, float("inf"))  # m/s of a frame's root speed
POSTURE_HALF = 5  # frames either side: the root's travel over a third of a second (one step) gives its direction
TRACK_WINDOW = 90  # frames either side of a frame's own time within which its nearest path point is sought
TRACK_BINS = (0.0, 0.3, 1.0, 1.5, 2.5, float("inf"))  # m/s of the path's own speed at a frame
FEATURE_GROUPS = {"kinetic_h": slice(0, 15), "kinetic_v": slice(15, 30), "acceleration": slice(30, 45)}


def heldout_paths(n: int, seconds: float, seed: int, max_speed: float | None = None) -> np.ndarray:
    """(n, frames, 2) seeded held-out paths at 30 Hz from the training path generator."""
    import dataclasses

    import jax

    from chatdyn.pedestrian.env import EnvConfig, random_path

    cfg = EnvConfig() if max_speed is None else dataclasses.replace(EnvConfig(), max_speed=max_speed)
    frames = int(round(seconds * FPS)) + 1
    base = jax.random.fold_in(jax.random.PRNGKey(7_000_003), seed)  # training never folds this base
    keys = jax.vmap(lambda i: jax.random.fold_in(base, i))(np.arange(n))
    pts, _ = jax.jit(jax.vmap(lambda k: random_path(k, cfg, frames, 1.0 / FPS)))(keys)
    return np.asarray(pts, np.float64)


def planner_eval_paths(n: int, seconds: float, seed: int) -> np.ndarray:
    """(n, frames, 2) pedestrian paths from offline plans of the planner evaluation's instructions."""
    from chatdyn.pedestrian.plan_paths import planner_paths

    root = Path(__file__).resolve().parent
    items = [it for f in ("plan_instructions.json", "plan_heldout.json", "plan_heldout2.json")
             for it in json.loads((root / f).read_text())]
    jobs: dict[str, list[str]] = {}
    for it in items:
        jobs.setdefault(it["map"], []).append(it["instruction"])
    frames = int(round(seconds * FPS)) + 1
    return planner_paths(n, frames, seed=seed, duration=seconds + 2.0, jobs=sorted(jobs.items())).astype(np.float64)


def kinetic_features(body_pos: np.ndarray, fps: float = FPS) -> np.ndarray:
    """(W, 15, 3) body positions of one window -> (45,) kinetic features."""
    v = np.diff(body_pos, axis=0) * fps
    a = np.diff(v, axis=0) * fps
    ke_h = 0.5 * np.mean(np.sum(v[..., :2] ** 2, axis=-1), axis=0)
    ke_v = 0.5 * np.mean(v[..., 2] ** 2, axis=0)
    acc = np.mean(np.linalg.norm(a, axis=-1), axis=0)
    return np.concatenate([ke_h, ke_v, acc])


def windows(body_pos: np.ndarray, window: int = WINDOW, stride: int = STRIDE) -> list[np.ndarray]:
    return [body_pos[s:s + window] for s in range(0, body_pos.shape[0] - window + 1, stride)]


def upright_features(body_pos: np.ndarray, upright: np.ndarray) -> np.ndarray:
    """Kinetic features (N, 45) of the windows of body_pos (paths, T, 15, 3) that end before each path's first
    fall (`upright` (paths, T): frames before it). A body lying on the floor has near-zero kinetic features, which
    the Frechet distance does not tell from walking: a baseline that fell in every run-up scored an FID near
    ours (session 33). Falls are counted apart."""
    feats = [kinetic_features(w) for bp, up in zip(body_pos, upright) for w in windows(bp[:int(up.sum())])]
    return np.asarray(feats).reshape(-1, 3 * body_pos.shape[2])


def reference_features(library) -> tuple[np.ndarray, np.ndarray]:
    """Kinetic features of all reference windows (N, 45) and each window's mean root speed (N,)."""
    feats, speeds = [], []
    for s, n in zip(library.clip_start, library.clip_len):
        bp = library.body_pos[s:s + n]
        for w in windows(bp):
            feats.append(kinetic_features(w))
            speeds.append(np.linalg.norm(w[-1, 0, :2] - w[0, 0, :2]) / ((len(w) - 1) / FPS))
    return np.asarray(feats), np.asarray(speeds)


def frechet_distance(a: np.ndarray, b: np.ndarray) -> float:
    """|mu_a - mu_b|^2 + tr(S_a + S_b - 2 (S_a S_b)^1/2) of Gaussian fits (rows are samples)."""
    mu1, mu2 = a.mean(0), b.mean(0)
    s1, s2 = np.atleast_2d(np.cov(a, rowvar=False)), np.atleast_2d(np.cov(b, rowvar=False))
    # tr (S1 S2)^1/2 = tr (S1^1/2 S2 S1^1/2)^1/2, a symmetric PSD matrix: stable through eigh
    lam, vec = np.linalg.eigh(s1)
    r1 = (vec * np.sqrt(np.maximum(lam, 0.0))) @ vec.T
    tr_sqrt = np.sum(np.sqrt(np.maximum(np.linalg.eigvalsh(r1 @ s2 @ r1), 0.0)))
    return float(np.sum((mu1 - mu2) ** 2) + np.trace(s1) + np.trace(s2) - 2 * tr_sqrt)


def diversity(f: np.ndarray, pairs: int = 2000, seed: int = 0) -> float:
    if len(f) < 2:
        return float("nan")
    rng = np.random.default_rng(seed)
    i, j = rng.integers(0, len(f), pairs), rng.integers(0, len(f), pairs)
    keep = i != j
    return float(np.mean(np.linalg.norm(f[i[keep]] - f[j[keep]], axis=1)))


def by_speed(paths: np.ndarray, ef: np.ndarray, fell: np.ndarray) -> list[dict]:
    """Paths, falls and E_f per bin of the path's mean speed (SPEED_BINS); empty bins are kept, with E_f None."""
    mean_speed = np.linalg.norm(np.diff(paths, axis=1), axis=-1).mean(axis=1) * FPS
    rows = []
    for lo, hi in zip(SPEED_BINS[:-1], SPEED_BINS[1:]):
        m = (mean_speed >= lo) & (mean_speed < hi)
        rows.append({"lo": lo, "hi": hi, "paths": int(m.sum()), "falls": int(fell[m].sum()),
                     "E_f": float(ef[m].mean()) if m.any() else None})
    return rows


def error_budget(paths: np.ndarray, ef: np.ndarray, fell: np.ndarray) -> dict:
    """Where E_f's summed frame error comes from: shares on fallen paths and on the first START_S seconds
    of upright paths that start at FAST_START or faster; upright E_f after the start (steady following);
    and per START_BINS bin of start speed: paths, falls, upright E_f over the start and after it."""
    from chatdyn.pedestrian.env import start_speed

    n0 = min(int(round(START_S * FPS)), ef.shape[1])
    v0, up, total = start_speed(paths, FPS, np), ~fell, max(float(ef.sum()), 1e-12)

    def mean(x):
        return float(x.mean()) if x.size else None

    rows = []
    for lo, hi in zip(START_BINS[:-1], START_BINS[1:]):
        m = (v0 >= lo) & (v0 < hi)
        rows.append({"lo": lo, "hi": hi, "paths": int(m.sum()), "falls": int((m & fell).sum()),
                     "E_f_start": mean(ef[m & up, :n0]), "E_f_after": mean(ef[m & up, n0:])})
    fast = up & (v0 >= FAST_START)
    return {"fallen_share": float(ef[fell].sum()) / total, "fast_start_share": float(ef[fast, :n0].sum()) / total,
            "E_f_upright_after_start": mean(ef[up, n0:]), "start_s": n0 / FPS, "by_start_speed": rows}


def intervals(ef_path: np.ndarray, fell: np.ndarray, seed: int = 0) -> dict:
    """95 % intervals over the path set: E_f (the mean of per-path means, every path has the same frames) by a
    BCa bootstrap over paths, the fall rate by Wilson's score interval. With ~1.5 % falls on 1024 paths the fall
    rate alone spans about +-0.8 points, so a target at 2 % is judged by more than the point value."""
    from scipy import stats

    ef_path = np.asarray(ef_path, np.float64)
    falls = stats.binomtest(int(np.sum(fell)), int(len(fell))).proportion_ci(0.95, method="wilson")
    if len(ef_path) < 2:  # no spread to resample from
        return {"E_f": None, "fall_rate": [float(falls.low), float(falls.high)]}
    boot = stats.bootstrap((ef_path,), np.mean, confidence_level=0.95, n_resamples=2000, method="BCa",
                           rng=np.random.default_rng(seed)).confidence_interval
    return {"E_f": [float(boot.low), float(boot.high)], "fall_rate": [float(falls.low), float(falls.high)]}


def fall_contexts(paths: np.ndarray, fell: np.ndarray) -> dict:
    """Each fallen path's first fall by what its path asked over the FALL_LOOKBACK frames before it, the
    first of FALL_CONTEXTS that applies: "start" (the fall comes within START_S of the start), "speed
    change" (the path's speed changes at FALL_HARD_ACCEL or more), "turn" (its direction turns at
    FALL_TURN_RATE or more where it moves), "fast" (mean speed FAST_START or more), else "walking".
    paths (n, T, 2), fell (n, T) per frame. Returns counts per context and one row per fall (path index,
    frame, context, the window's mean speed, peak |acceleration| and peak turn rate), to replay it: the
    first FALL_ROWS of them, and how many more there were."""
    counts, rows = {c: 0 for c in FALL_CONTEXTS}, []
    for i in np.flatnonzero(fell.any(axis=1)):
        f = int(np.argmax(fell[i]))
        seg = np.diff(paths[i, max(f - FALL_LOOKBACK, 0):f + 1], axis=0) * FPS  # (frames, 2) velocity
        if len(seg) == 0:  # fell at frame 0: the start itself
            seg = np.zeros((1, 2))
        speed = np.linalg.norm(seg, axis=-1)
        accel = np.abs(np.diff(speed)) * FPS
        moving = speed > FALL_MOVING
        turn = 0.0
        if moving.sum() > 1:
            ang = np.unwrap(np.arctan2(seg[moving, 1], seg[moving, 0]))
            turn = float(np.degrees(np.abs(np.diff(ang))).max() * FPS)
        stats = {"speed": float(speed.mean()), "accel": float(accel.max(initial=0.0)), "turn_deg_s": turn}
        if f < START_S * FPS:
            ctx = "start"
        elif stats["accel"] >= FALL_HARD_ACCEL:
            ctx = "speed change"
        elif turn >= FALL_TURN_RATE:
            ctx = "turn"
        elif stats["speed"] >= FAST_START:
            ctx = "fast"
        else:
            ctx = "walking"
        counts[ctx] += 1
        rows.append({"path": int(i), "frame": f, "context": ctx, **stats})
    return {"counts": counts, "falls": rows[:FALL_ROWS], "falls_not_listed": max(len(rows) - FALL_ROWS, 0)}


def path_distance(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance of each point (T, 2) to the polyline `path` (L, 2)."""
    a, b = path[:-1], path[1:]
    ab = b - a
    L2 = np.maximum(np.sum(ab**2, axis=1), 1e-12)
    t = np.clip(np.einsum("tld,ld->tl", points[:, None] - a[None], ab) / L2, 0, 1)
    proj = a[None] + t[..., None] * ab[None]
    return np.min(np.linalg.norm(points[:, None] - proj, axis=-1), axis=1)


def along_track(points: np.ndarray, path: np.ndarray, window: int = TRACK_WINDOW) -> np.ndarray:
    """Signed along-track error (T,) of points (T, 2) against a timed path (T, 2): the arc length of each
    point's nearest path point minus that of the path point of its own time (- behind, + ahead).

    The nearest point is sought within `window` frames of the point's own time, so a path that doubles
    back or stops and starts again does not send the projection to another pass over the same place."""
    T = len(path)
    if T < 2:
        return np.zeros(T)
    seg = path[1:] - path[:-1]
    seg_len = np.linalg.norm(seg, axis=-1)
    arc = np.concatenate([[0.0], np.cumsum(seg_len)])
    idx = np.clip(np.arange(T)[:, None] + np.arange(-window, window)[None], 0, T - 2)  # (T, 2 window) segments
    u = np.clip(np.einsum("twd,twd->tw", points[:, None] - path[idx], seg[idx]) / np.maximum(seg_len[idx] ** 2, 1e-12),
                0, 1)
    dist = np.linalg.norm(points[:, None] - (path[idx] + u[..., None] * seg[idx]), axis=-1)
    k = np.argmin(dist, axis=1)
    rows = np.arange(T)
    return arc[idx[rows, k]] + u[rows, k] * seg_len[idx[rows, k]] - arc


def track_split(root: np.ndarray, paths: np.ndarray, ok: np.ndarray, ef: np.ndarray, ep: np.ndarray) -> list[dict]:
    """E_f split into along-track and cross-track parts per TRACK_BINS bin of the path's own speed, over
    upright frames (`ok`), given the per-frame E_f `ef` and cross-track distance `ep` (path_distance), all
    (paths, T): frames, E_f, mean signed along-track error (- behind), mean absolute along-track error, mean
    cross-track distance (the E_path of those frames), and the lag in s (minus the signed along-track error over
    the bin's mean path speed; none below 0.3 m/s, where a lag in time means little).
    A policy that keeps to the path but trails it shows a large along-track and a small cross-track part."""
    rows = []
    for r, p, k, e, d in zip(root, paths, ok, ef, ep):
        speed = np.linalg.norm(np.gradient(p, axis=0), axis=-1) * FPS
        rows.append(np.stack([speed, e, along_track(r, p), d], -1)[k])
    samples = np.concatenate(rows) if rows else np.zeros((0, 4))
    out = []
    for lo, hi in zip(TRACK_BINS[:-1], TRACK_BINS[1:]):
        s = samples[(samples[:, 0] >= lo) & (samples[:, 0] < hi)]
        mean = (lambda c: float(c.mean())) if len(s) else (lambda c: None)
        lag = float(-s[:, 2].mean() / s[:, 0].mean()) if len(s) and lo >= 0.3 else None
        out.append({"lo": lo, "hi": hi, "frames": int(len(s)), "E_f": mean(s[:, 1]), "along_m": mean(s[:, 2]),
                    "abs_along_m": mean(np.abs(s[:, 2])), "cross_m": mean(s[:, 3]), "lag_s": lag})
    return out


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    """wxyz quaternions (..., 4) -> rotation matrices (..., 3, 3)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(q.reshape(-1, 4), scalar_first=True).as_matrix().reshape(*q.shape[:-1], 3, 3)


def sole_corners() -> tuple[list[int], np.ndarray]:
    """Body indices (into humanoid.BODY_NAMES) of the feet and the 8 corners of each foot's box geom in
    its body frame, (2, 8, 3), read from the model."""
    from itertools import product

    from chatdyn.pedestrian import humanoid as H

    m = H.model()
    signs = np.array(list(product((-1.0, 1.0), repeat=3)))
    corners = []
    for name in FEET:
        g = m.geom(name)
        corners.append(g.pos + (signs * g.size) @ _quat_to_mat(g.quat).T)
    return [H.BODY_NAMES.index(n) for n in FEET], np.stack(corners)


def foot_contact_samples(xpos: np.ndarray, xquat: np.ndarray, ok: np.ndarray) -> dict:
    """Per-sample foot contact quantities of (N, T, 15, 3) body positions and (N, T, 15, 4) wxyz
    orientations; ok (N, T): frames to count. Returns "touch" (flags of counted foot-frames), "depth"
    (m below the floor of touching foot-frames) and "slide" (m/s of touching-in-both frame pairs)."""
    ids, local = sole_corners()
    c = xpos[:, :, ids, None, :] + np.einsum("ntfij,fcj->ntfci", _quat_to_mat(xquat[:, :, ids]), local)  # (N,T,2,8,3)
    low = c[..., 2].argmin(-1)  # (N, T, 2): the lowest corner
    height = np.take_along_axis(c[..., 2], low[..., None], -1)[..., 0]
    touch = (height < CONTACT_HEIGHT) & ok[..., None]
    pair = touch[:, 1:] & touch[:, :-1]
    idx = low[:, :-1, :, None, None]
    p0 = np.take_along_axis(c[:, :-1, ..., :2], idx, 3)[..., 0, :]
    p1 = np.take_along_axis(c[:, 1:, ..., :2], idx, 3)[..., 0, :]
    slide = np.linalg.norm(p1 - p0, axis=-1) * FPS
    return {"touch": (height < CONTACT_HEIGHT)[ok[..., None].repeat(2, -1)], "depth": np.maximum(-height, 0.0)[touch],
            "slide": slide[pair]}


def foot_contact_summary(samples: list[dict]) -> dict:
    """Pooled figures of foot_contact_samples results (see the module doc)."""
    touch, depth, slide = (np.concatenate([s[k] for s in samples]) for k in ("touch", "depth", "slide"))
    nan = float("nan")
    return {"contact_share": float(touch.mean()) if touch.size else nan,
            "foot_slide": float(slide.mean()) if slide.size else nan,
            "penetration_mm": 1e3 * float(depth.mean()) if depth.size else nan,
            "penetration_p99_mm": 1e3 * float(np.percentile(depth, 99)) if depth.size else nan}


def reference_foot_contact(library) -> dict:
    """foot_contact_summary of the clips' own poses (forward kinematics of every frame, per clip)."""
    import mujoco

    from chatdyn.pedestrian import humanoid as H

    m = H.model()
    d = mujoco.MjData(m)
    xpos, xquat = np.empty((library.num_frames, 15, 3)), np.empty((library.num_frames, 15, 4))
    for i, q in enumerate(library.qpos):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        xpos[i], xquat[i] = d.xpos[1:], d.xquat[1:]
    return foot_contact_summary([foot_contact_samples(xpos[None, s:s + n], xquat[None, s:s + n], np.ones((1, n), bool))
                                 for s, n in zip(library.clip_start, library.clip_len)])


def gait_samples(body_pos: np.ndarray, ok: np.ndarray | None = None) -> np.ndarray:
    """(n, T, 15, 3) body positions -> (m, 2) rows (mean root speed m/s, steps/s) of GAIT_WINDOW windows.

    A step is a swap of which foot is ahead along the direction of travel (the root's displacement
    over +-5 frames), counted when the fore-aft gap between the feet crosses from beyond
    +STEP_HYSTERESIS to beyond -STEP_HYSTERESIS or back, so foot jitter does not count. Windows
    with a frame after a fall (`ok` False) or slower than GAIT_MIN_SPEED (no gait to count) are left out.
    """
    from chatdyn.pedestrian import humanoid as H

    rf, lf = H.BODY_NAMES.index("right_foot"), H.BODY_NAMES.index("left_foot")
    rows = []
    for i, bp in enumerate(body_pos):
        root = bp[:, 0, :2]
        T = len(root)
        idx = np.arange(T)
        d = root[np.minimum(idx + 5, T - 1)] - root[np.maximum(idx - 5, 0)]
        d = d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
        gap = np.sum((bp[:, rf, :2] - bp[:, lf, :2]) * d, axis=-1)
        for s in range(0, T - GAIT_WINDOW + 1, GAIT_WINDOW // 2):
            if ok is not None and not ok[i, s:s + GAIT_WINDOW].all():
                continue
            speed = np.linalg.norm(root[s + GAIT_WINDOW - 1] - root[s]) / ((GAIT_WINDOW - 1) / FPS)
            if speed < GAIT_MIN_SPEED:
                continue
            g = gap[s:s + GAIT_WINDOW]
            side = np.where(g > STEP_HYSTERESIS, 1, np.where(g < -STEP_HYSTERESIS, -1, 0))
            side = side[side != 0]
            rows.append((speed, np.sum(side[1:] != side[:-1]) / (GAIT_WINDOW / FPS)))
    return np.asarray(rows, dtype=float).reshape(-1, 2)


def gait_summary(samples: np.ndarray) -> list[dict]:
    """Cadence (steps/s) and step length (m) per GAIT_BINS speed bin of gait_samples rows."""
    out = []
    for lo, hi in zip(GAIT_BINS[:-1], GAIT_BINS[1:]):
        m = (samples[:, 0] >= lo) & (samples[:, 0] < hi)
        sp, cad = samples[m, 0], samples[m, 1]
        stepping = cad > 0  # a window that moves without a step (sliding) has no step length
        out.append({"lo": lo, "hi": hi, "windows": int(m.sum()),
                    "cadence": float(cad.mean()) if m.any() else None,
                    "step_length": float(np.mean(sp[stepping] / cad[stepping])) if stepping.any() else None})
    return out


def posture_samples(qpos: np.ndarray, ok: np.ndarray | None = None) -> np.ndarray:
    """(n, T, 35) MuJoCo qpos -> (m, 5) rows per upright moving frame: root speed (m/s), the direction of
    travel minus the pelvis heading (degrees, signed: + when the pelvis is turned right of where it goes),
    the root's lateral velocity in the heading frame (m/s, + to the left), and the right and left
    shoulder_x angles (degrees; abduction is - on the right, + on the left).

    A lopsided gait (pelvis turned one way off the path, arms thrown out) shows here where the kinetic
    FID only sees "different"; the library holds every clip and its mirror, so its signed means are ~0.
    Frames closer than POSTURE_HALF to a clip's ends, after a fall (`ok` False) or slower than
    GAIT_MIN_SPEED are left out."""
    from chatdyn.pedestrian import features as Fe
    from chatdyn.pedestrian import humanoid as H

    rs, ls = 7 + H.JOINT_NAMES.index("right_shoulder_x"), 7 + H.JOINT_NAMES.index("left_shoulder_x")
    rows = []
    k = POSTURE_HALF
    for i, q in enumerate(qpos):
        if len(q) <= 2 * k:
            continue
        vel = (q[2 * k:, :2] - q[:-2 * k, :2]) / (2 * k / FPS)  # frames k .. T-k-1
        yaw = np.asarray(Fe.heading(q[k:-k, 3:7]), np.float64)
        speed = np.linalg.norm(vel, axis=-1)
        off = np.angle(np.exp(1j * (np.arctan2(vel[:, 1], vel[:, 0]) - yaw)))
        lateral = -np.sin(yaw) * vel[:, 0] + np.cos(yaw) * vel[:, 1]
        keep = speed >= GAIT_MIN_SPEED
        if ok is not None:
            keep &= ok[i, k:len(q) - k]
        rows.append(np.stack([speed, np.degrees(off), lateral, np.degrees(q[k:-k, rs]), np.degrees(q[k:-k, ls])],
                             -1)[keep])
    return np.concatenate(rows) if rows else np.zeros((0, 5))


def posture_summary(samples: np.ndarray) -> list[dict]:
    """Per POSTURE_BINS speed bin of posture_samples rows: frames, mean signed and mean absolute heading
    offset (deg), mean lateral velocity (m/s), mean right / left shoulder_x (deg)."""
    out = []
    for lo, hi in zip(POSTURE_BINS[:-1], POSTURE_BINS[1:]):
        s = samples[(samples[:, 0] >= lo) & (samples[:, 0] < hi)]
        mean = (lambda c: float(c.mean())) if len(s) else (lambda c: None)
        out.append({"lo": lo, "hi": hi, "frames": int(len(s)), "offset_deg": mean(s[:, 1]),
                    "abs_offset_deg": mean(np.abs(s[:, 1])), "lateral_m_s": mean(s[:, 2]),
                    "shoulder_x_right_deg": mean(s[:, 3]), "shoulder_x_left_deg": mean(s[:, 4])})
    return out


def _standardised(feats: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both feature sets in the reference windows' standard units."""
    mu, sd = ref.mean(0), ref.std(0) + 1e-6
    return (feats - mu) / sd, (ref - mu) / sd


def realism_by_group(feats: np.ndarray, ref: np.ndarray) -> dict:
    """FID of each kinetic feature group alone (which of them the distance comes from)."""
    g, r = _standardised(feats, ref)
    return {name: frechet_distance(g[:, sl], r[:, sl]) for name, sl in FEATURE_GROUPS.items()}


def evaluate(policy, paths: np.ndarray, seed: int, backend: str = "mjx",
             retries: int = 0, lead: int | None = None) -> tuple[dict, np.ndarray]:
    """Metrics of one policy on one path set (one simulation per path), and its kinetic feature windows;
    with retries > 0 also "retried": the figures of what the executor returns when each fallen path is
    simulated again up to `retries` times (executor.retry_falls). Each path has the executor's run-up of `lead`
    frames (default executor.LEAD_IN_FRAMES; 0: the humanoid is put down at the path's first point)."""
    import jax

    from chatdyn.pedestrian import executor

    key = jax.random.PRNGKey(seed)
    lead = executor.LEAD_IN_FRAMES if lead is None else lead
    rec = executor.rollout(policy, list(paths), key, backend=backend, lead=lead)
    n = paths.shape[1]
    root = rec["xpos"][:, :n, 0, :2]
    ef = np.linalg.norm(root - paths, axis=-1)
    ep = np.stack([path_distance(r, p) for r, p in zip(root, paths)])
    fell = rec["fell"][:, :n].any(axis=1)
    retried = None
    if retries > 0:
        rec2, kept = executor.retry_falls(policy, list(paths), key, rec, retries, backend=backend, lead=lead)
        ef2, ep2, fell2 = ef.mean(axis=1), ep.mean(axis=1), fell.copy()
        for i in np.flatnonzero(kept):
            r2 = rec2["xpos"][i, :n, 0, :2]
            ef2[i], ep2[i] = np.linalg.norm(r2 - paths[i], axis=-1).mean(), path_distance(r2, paths[i]).mean()
            fell2[i] = bool(rec2["fell"][i, :n].any())
        retried = {"retries": retries, "first_falls": int(fell.sum()), "upright_on_retry": int((kept > 0).sum()),
                   "E_f": float(ef2.mean()), "E_path": float(ep2.mean()), "fall_rate": float(fell2.mean()),
                   "E_f_no_fall": float(ef2[~fell2].mean()) if (~fell2).any() else float("nan"),
                   "ci95": intervals(ef2, fell2, seed)}
    finite = bool(np.isfinite(rec["xpos"]).all())
    upright = ~np.logical_or.accumulate(rec["fell"][:, :n], axis=1)  # frames before a path's first fall
    feats = upright_features(rec["xpos"][:, :n], upright)
    foot = foot_contact_summary([foot_contact_samples(rec["xpos"][:, :n], rec["xquat"][:, :n], upright)])
    gait = gait_summary(gait_samples(rec["xpos"][:, :n], upright))
    posture = posture_summary(posture_samples(rec["qpos"][:, :n], upright))
    return {"foot": foot, "gait": gait, "posture": posture, "track": track_split(root, paths, upright, ef, ep),
            "fall_contexts": fall_contexts(paths, rec["fell"][:, :n]),
            "E_f": float(ef.mean()), "E_path": float(ep.mean()), "E_f_no_fall": float(ef[~fell].mean()) if (~fell).any()
            else float("nan"), "fall_rate": float(fell.mean()), "paths": int(len(paths)), "frames": int(n),
            "finite": finite, "by_speed": by_speed(paths, ef, fell), "budget": error_budget(paths, ef, fell),
            "ci95": intervals(ef.mean(axis=1), fell, seed), **({"retried": retried} if retried else {})}, feats


def realism(feats: np.ndarray, ref: np.ndarray) -> dict:
    if len(feats) < 2 or len(ref) < 2:  # no upright motion to compare (every path fell at once), or no reference
        return {"FID": float("nan"), "Div": float("nan"), "windows": int(len(feats)), "FID_by_group": {}}
    g, r = _standardised(feats, ref)
    return {"FID": frechet_distance(g, r), "Div": diversity(g), "windows": int(len(feats)),
            "FID_by_group": realism_by_group(feats, ref)}


def _finite_or_null(x):
    """NaN/inf -> null, so the JSON file is strict JSON."""
    if isinstance(x, dict):
        return {k: _finite_or_null(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite_or_null(v) for v in x]
    if isinstance(x, float) and not np.isfinite(x):
        return None
    return x


def fmt(x, nd=3) -> str:
    return "—" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.{nd}f}"


def _bin_labels(bins, prefix: str = "") -> list[str]:
    """Column labels of speed bins: "1-1.5 m/s", ">= 2.5 m/s" for the open one."""
    return [prefix + (f"{lo:g}-{hi:g} m/s" if np.isfinite(hi) else f">= {lo:g} m/s") for lo, hi in zip(bins[:-1], bins[1:])]


def _speed_bin_header(bins) -> list[str]:
    """Header and rule of a markdown table with one column per speed bin."""
    return ["| Method | " + " | ".join(_bin_labels(bins)) + " |", "|---|" + "---|" * (len(bins) - 1)]


def _ci_cells(ci: dict) -> str:
    """'E_f interval | fall-rate interval' table cells of an `intervals` answer."""
    e, (f0, f1) = ci["E_f"], ci["fall_rate"]
    return f"{f'{fmt(e[0])}-{fmt(e[1])}' if e else '—'} | {fmt(100 * f0, 1)}-{fmt(100 * f1, 1)} %"


def markdown(result: dict) -> str:
    lines = ["# Pedestrian evaluation", "", f"Command: `{result['command']}`  ", f"Device: {result['device']} ({result.get('physics', 'mjx')} physics); "
             f"{result['paths']} held-out paths of {result['seconds']:g} s (seed {result['seed']}), "
             f"{result['low_paths']} low-speed (<= {LOW_SPEED:g} m/s) paths; eval wall {result['wall_s']:.0f} s.  ",
             f"Each path follows a run-up of {result.get('lead_in_frames', 0)} frames (executor.lead_in), simulated "
             "and cut: frame 0 is the pedestrian at the path's first point.", "",
             "| Method | E_f (m) ↓ | E_path (m) ↓ | fall rate ↓ | FID ↓ | Div ↑ | l-FID ↓ | l-Div ↑ |",
             "|---|---|---|---|---|---|---|---|"]
    ref = result["reference"]
    lines.append(f"| reference clips | — | — | — | — | {fmt(ref['Div'])} | — | {fmt(ref['l-Div'])} |")
    for name, r in result["methods"].items():
        if r is None:
            lines.append(f"| {name} | {result.get('missing', {}).get(name, 'not trained')} | | | | | | |")
            continue
        lines.append(f"| {name} | {fmt(r['E_f'])} | {fmt(r['E_path'])} | {fmt(100 * r['fall_rate'], 1)} % | "
                     f"{fmt(r['FID'], 2)} | {fmt(r['Div'], 2)} | {fmt(r['l-FID'], 2)} | {fmt(r['l-Div'], 2)} |")
    for name, ef in PAPER_EF.items():
        lines.append(f"| {name} | {ef:.3f} | | | | | | |")
    controls = [f"{n}: {r['control']} (`{r['weights']}`)" for n, r in result["methods"].items()
                if r is not None and r.get("control")]
    if controls:
        lines += ["", "Control: " + "; ".join(controls) + "."]
    ci_rows = [(n, r) for n, r in result["methods"].items() if r is not None and r.get("ci95")]
    if ci_rows:
        lines += ["", "95 % intervals over the held-out paths (see `intervals`: BCa bootstrap over paths for E_f, "
                  "Wilson's score interval for the fall rate):", "",
                  "| Method | E_f (m) | fall rate |", "|---|---|---|"]
        for name, r in ci_rows:
            lines.append(f"| {name} | {_ci_cells(r['ci95'])} |")
    retried = [(n, r) for n, r in result["methods"].items() if r is not None and r.get("retried")]
    if retried:
        lines += ["", "The executor's figures (what `track_pedestrians` returns): a pedestrian that fell is simulated "
                  "again from another start draw, up to the given number of times, and the first try that stays "
                  "upright replaces the fall (executor.retry_falls; each kept result is one whole rollout). The rows "
                  "above are one simulation per path:", "",
                  "| Method | paths | retries | falls first / upright on retry | E_f (m) ↓ | E_path (m) ↓ | "
                  "fall rate ↓ | E_f 95 % | fall rate 95 % |", "|---|---|---|---|---|---|---|---|---|"]
        for name, r in retried:
            for label, x in (("held-out", r["retried"]), ("planner", (r.get("planner") or {}).get("retried"))):
                if x:
                    lines.append(f"| {name} | {label} | {x['retries']} | {x['first_falls']} / "
                                 f"{x['upright_on_retry']} | {fmt(x['E_f'])} | {fmt(x['E_path'])} | "
                                 f"{fmt(100 * x['fall_rate'], 1)} % | {_ci_cells(x['ci95'])} |")
    if result.get("plan_paths"):
        lines += ["", f"Planner's pedestrian paths: {result['plan_paths']} trajectories of offline plans of the planner "
                  "evaluation's instructions (eval/plan_*.json), cut or held to the same length:", "",
                  "| Method | E_f (m) ↓ | E_path (m) ↓ | fall rate ↓ | E_f without falls (m) |", "|---|---|---|---|---|"]
        for name, r in result["methods"].items():
            if r is not None and r.get("planner"):
                pr = r["planner"]
                lines.append(f"| {name} | {fmt(pr['E_f'])} | {fmt(pr['E_path'])} | {fmt(100 * pr['fall_rate'], 1)} % | "
                             f"{fmt(pr['E_f_no_fall'])} |")
    lines += ["", "Foot contact (held-out paths, frames before a fall; see the module doc): a sole corner within "
              f"{100 * CONTACT_HEIGHT:g} cm of the floor touches it:", "",
              "| Method | feet touching | foot sliding (m/s) ↓ | penetration mean / p99 (mm) ↓ |", "|---|---|---|---|"]
    for name, f in [("reference clips (kinematic)", ref.get("foot"))] + [(n, r.get("foot")) for n, r in result["methods"].items()
                                                                      if r is not None]:
        if f:
            lines.append(f"| {name} | {fmt(100 * f['contact_share'], 0)} % | {fmt(f['foot_slide'], 3)} | "
                         f"{fmt(f['penetration_mm'], 1)} / {fmt(f['penetration_p99_mm'], 1)} |")
    lines += ["", "FID by kinetic feature group alone (held-out paths; horizontal and vertical kinetic energy, "
              "acceleration, 15 bodies each):", "", "| Method | FID | " + " | ".join(FEATURE_GROUPS) + " |",
              "|---|---|" + "---|" * len(FEATURE_GROUPS)]
    for name, r in result["methods"].items():
        if r is not None and r.get("FID_by_group"):
            lines.append(f"| {name} | {fmt(r['FID'], 1)} | " + " | ".join(fmt(r["FID_by_group"][k], 1) for k in FEATURE_GROUPS) + " |")
    lines += ["", f"Gait (held-out paths, {GAIT_WINDOW / FPS:g} s windows before a fall; steps/s and step length in m "
              "by the window's mean speed; see gait_samples):", "",
              *_speed_bin_header(GAIT_BINS)]

    def gait_cells(rows):
        return " | ".join(f"{fmt(b['cadence'], 2)} steps/s, {fmt(b['step_length'], 2)} m ({b['windows']})" if b["windows"]
                          else "—" for b in rows)

    for name, g in [("reference clips", ref.get("gait"))] + [(n, r.get("gait")) for n, r in result["methods"].items()
                                                            if r is not None]:
        if g:
            lines.append(f"| {name} | {gait_cells(g)} |")
    lines += ["", "Posture (held-out paths, upright frames; by the root's speed: direction of travel minus pelvis heading "
              "in degrees, signed / absolute; lateral root velocity in m/s; right / left shoulder_x in degrees; "
              "frames; see posture_samples):", "", *_speed_bin_header(POSTURE_BINS)]

    def posture_cells(rows):
        return " | ".join(f"{fmt(b['offset_deg'], 1)} / {fmt(b['abs_offset_deg'], 1)}, {fmt(b['lateral_m_s'], 2)}, "
                          f"{fmt(b['shoulder_x_right_deg'], 0)} / {fmt(b['shoulder_x_left_deg'], 0)} ({b['frames']})"
                          if b["frames"] else "—" for b in rows)

    for name, g in [("reference clips", ref.get("posture"))] + [(n, r.get("posture")) for n, r in result["methods"].items()
                                                               if r is not None]:
        if g:
            lines.append(f"| {name} | {posture_cells(g)} |")
    tracks = [(n, r["track"]) for n, r in result["methods"].items() if r is not None and r.get("track")]
    if tracks:
        lines += ["", "Along and across the path (held-out paths, upright frames, by the path's own speed at the "
                      "frame: E_f; signed along-track error, - behind; its mean absolute value; cross-track distance; "
                      "all in m; lag in s; frames; see track_split):", "", *_speed_bin_header(TRACK_BINS)]
        for name, t in tracks:
            lines.append(f"| {name} | " + " | ".join(
                f"{fmt(b['E_f'])}; {fmt(b['along_m'])} / {fmt(b['abs_along_m'])}, {fmt(b['cross_m'])}; "
                f"{fmt(b['lag_s'], 2)} s ({b['frames']})" if b["frames"] else "—" for b in t) + " |")
    lines += ["", "Held-out paths by their mean speed (falls / paths, E_f in m):", "",
              *_speed_bin_header(SPEED_BINS)]
    for name, r in result["methods"].items():
        if r is not None and r.get("by_speed"):
            lines.append(f"| {name} | " + " | ".join(f"{b['falls']} / {b['paths']}, {fmt(b['E_f'])}" for b in r["by_speed"]) + " |")
    contexts = [(n, r["fall_contexts"]) for n, r in result["methods"].items() if r is not None and r.get("fall_contexts")]
    if contexts:
        lines += ["", f"Falls on the held-out paths by what the path asked in the {FALL_LOOKBACK / FPS:g} s before each "
                      f"(first that applies: within {START_S:g} s of the start; speed changing at >= {FALL_HARD_ACCEL:g} "
                      f"m/s^2; turning at >= {FALL_TURN_RATE:g} deg/s; mean speed >= {FAST_START:g} m/s; else walking; "
                      "the JSON lists each fall's path and frame):", "",
                  "| Method | " + " | ".join(FALL_CONTEXTS) + " |", "|---|" + "---|" * len(FALL_CONTEXTS)]
        for name, c in contexts:
            lines.append(f"| {name} | " + " | ".join(str(c["counts"][k]) for k in FALL_CONTEXTS) + " |")
    budgets = [(n, r["budget"]) for n, r in result["methods"].items() if r is not None and r.get("budget")]
    if budgets:
        b0 = budgets[0][1]
        lines += ["", f"Where E_f comes from (held-out paths by their start speed; falls / paths, upright E_f in m over "
                      f"the first {b0['start_s']:g} s / after). Shares of the summed frame error: on fallen paths, and in "
                      f"the first {b0['start_s']:g} s of upright paths starting at >= {FAST_START:g} m/s:", "",
                  "| Method | fallen share | fast-start share | upright E_f after start | "
                  + " | ".join(_bin_labels(START_BINS, "start ")) + " |",
                  "|---|---|---|---|" + "---|" * (len(START_BINS) - 1)]
        for name, b in budgets:
            lines.append(f"| {name} | {fmt(100 * b['fallen_share'], 1)} % | {fmt(100 * b['fast_start_share'], 1)} % | "
                         f"{fmt(b['E_f_upright_after_start'])} | " + " | ".join(
                             f"{r['falls']} / {r['paths']}, {fmt(r['E_f_start'])} / {fmt(r['E_f_after'])}"
                             for r in b["by_start_speed"]) + " |")
    lines += ["", "Targets: E_f <= 0.10 m with fall rate <= 2 % over 10 s paths; FID better than both baselines.",
              "Kinetic-feature FID/Div are ours (see eval/pedestrian_eval.py), not comparable to the paper's numbers."]
    for name, r in result["methods"].items():
        if r is not None and r.get("meta"):
            lines.append(f"- {name} ({r.get('control', 'direct PD targets')}): {r['meta']}")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", type=Path, required=True,
                    help="ours: PPO + AMP (the hierarchical export of --hierarchy high, or any policy)")
    ap.add_argument("--no-amp-weights", type=Path, default=None, help="baseline: PPO without AMP")
    ap.add_argument("--direct-pd-weights", type=Path, default=None, help="baseline: plain AMP, direct PD actions")
    ap.add_argument("--paths", type=int, default=256)
    ap.add_argument("--low-paths", type=int, default=None, help="low-speed paths (default: --paths)")
    ap.add_argument("--plan-paths", type=int, default=256, help="pedestrian paths from offline plans (0: none)")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backend", choices=["mjx", "native"], default="mjx",
                    help="physics of the rollouts: mjx (what the policy was trained in; default) or native C MuJoCo")
    ap.add_argument("--retries", type=int, default=None,
                    help="ours also as the executor returns it, a fallen path simulated again up to this many times "
                         "(default: the executor's RETRIES; 0: one simulation per path only)")
    ap.add_argument("--lead-in", type=int, default=None,
                    help="frames of run-up simulated before each path and cut (default: the executor's "
                         "LEAD_IN_FRAMES; 0: start at the path's first point, as before session 33)")
    ap.add_argument("--out", type=Path, default=Path("eval/results/pedestrian"), help="writes OUT.json and OUT.md")
    args = ap.parse_args(argv)
    import jax

    from chatdyn.pedestrian import executor
    from chatdyn.pedestrian.motion.library import load_default_library

    t0 = time.time()
    lead = executor.LEAD_IN_FRAMES if args.lead_in is None else args.lead_in
    low_n = args.low_paths if args.low_paths is not None else args.paths
    paths = heldout_paths(args.paths, args.seconds, args.seed)
    low = heldout_paths(low_n, args.seconds, args.seed + 1, max_speed=LOW_SPEED)
    planned = planner_eval_paths(args.plan_paths, args.seconds, args.seed) if args.plan_paths > 0 else None
    library = load_default_library()
    ref, ref_speed = reference_features(library)
    ref_low = ref[ref_speed < LOW_SPEED]
    norm_low, norm_all = _standardised(ref_low, ref)
    result = {"command": "python " + " ".join([sys.argv[0]] + list(argv if argv is not None else sys.argv[1:])),
              "device": str(jax.devices()[0]), "physics": args.backend, "paths": args.paths, "low_paths": low_n,
              "plan_paths": args.plan_paths, "seconds": args.seconds, "seed": args.seed, "lead_in_frames": lead,
              "reference": {"windows": int(len(ref)), "low_windows": int(len(ref_low)),
                                               "Div": diversity(norm_all), "l-Div": diversity(norm_low),
                                               "foot": reference_foot_contact(library),
                                               "gait": gait_summary(np.concatenate(
                                                   [gait_samples(library.body_pos[None, st:st + n])
                                                    for st, n in zip(library.clip_start, library.clip_len)])),
                                               "posture": posture_summary(posture_samples(
                                                   [library.qpos[st:st + n]
                                                    for st, n in zip(library.clip_start, library.clip_len)]))},
              "methods": {}}
    for name, w in (("ours (PPO + AMP)", args.weights), ("PPO without AMP", args.no_amp_weights),
                    ("AMP, direct PD", args.direct_pd_weights)):
        if w is None:
            result["methods"][name] = None
            continue
        policy = executor.load_policy(w)
        tries = (executor.RETRIES if args.retries is None else args.retries) if name == "ours (PPO + AMP)" else 0
        r, feats = evaluate(policy, paths, args.seed, args.backend, tries, lead)
        r_low, feats_low = evaluate(policy, low, args.seed + 1, args.backend, lead=lead)
        r.update(realism(feats, ref))
        lo = realism(feats_low, ref_low)
        control = ("direct PD targets" if policy.low is None else
                   "hierarchical: residual %d-D on a PULSE prior + decoder" % policy.low.latent_dim
                   if policy.low_key[0] == "pulse" else
                   "hierarchical: latent %d-D over a pretrained low level" % policy.low.latent_dim)
        if planned is not None:
            r["planner"] = evaluate(policy, planned, args.seed + 2, args.backend, tries, lead)[0]
        r.update({"l-FID": lo["FID"], "l-Div": lo["Div"], "low": r_low, "weights": str(w), "control": control,
                  "meta": {k: policy.meta.get(k) for k in ("command", "iteration", "device") if k in policy.meta}})
        result["methods"][name] = r
        print(name, json.dumps({k: v for k, v in r.items() if k not in ("low", "meta", "planner", "fall_contexts",
                                                                          "retried")}),
              flush=True)
    ours = result["methods"]["ours (PPO + AMP)"]
    if result["methods"]["AMP, direct PD"] is None and ours["control"] == "direct PD targets":
        # the policy given as ours is itself of the baseline's form: say so rather than compare it to nothing
        result["missing"] = {"AMP, direct PD": "the row above: that policy has direct PD actions (the hierarchical "
                                               "form, ours in the paper's sense, is weights/policy.msgpack: "
                                               "pass it as --weights and this one as --direct-pd-weights)"}
    result["wall_s"] = time.time() - t0
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(_finite_or_null(result), indent=1, default=str))
    md = markdown(result)
    args.out.with_suffix(".md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Reference trajectories for training and evaluation, made the planner's way.

Random keypoint paths go through `plan.curves.keypoints_to_trajectory` (Bézier + speed profile,
with the planner's curve speed cap), so they carry the planner's infeasibilities: kinks at
keypoints, curvature spikes, speed ramps into bends. An `uncapped_share` of them ignores
curvature altogether (the speeds an instruction or a hand-made plan may ask for; with the
vehicle's grip limit such bends cannot be followed at all: a stress set, and a training share so
the policy learns to run wide gracefully). All references are padded to one length T with their
true `length`, so one compiled rollout serves every reference.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ..plan.curves import VEHICLE_LATERAL_ACCEL, keypoints_to_trajectory
from ..schema import Trajectory


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Reference:
    """A time-indexed plan padded to T frames (frames past `length` repeat the last one)."""

    xy: jax.Array  # (T, 2)
    heading: jax.Array  # (T,)
    speed: jax.Array  # (T,)
    length: jax.Array  # () int32, number of valid frames

    @property
    def horizon(self) -> int:
        return self.xy.shape[-2]


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Obstacles:
    """Up to K static circles; `mask` marks the real ones."""

    xy: jax.Array  # (K, 2)
    radius: jax.Array  # (K,)
    mask: jax.Array  # (K,) bool


def no_obstacles(k: int) -> Obstacles:
    return Obstacles(jnp.zeros((k, 2), jnp.float32), jnp.ones((k,), jnp.float32), jnp.zeros((k,), bool))


def pad_trajectory(traj: Trajectory, horizon: int) -> dict:
    """numpy arrays of one trajectory padded (or cut) to `horizon` frames."""
    n = min(len(traj), horizon)
    if n == 0:
        raise ValueError("empty trajectory")
    idx = np.minimum(np.arange(horizon), n - 1)
    heading = np.unwrap(traj.heading[:n])
    return {"xy": traj.xy[:n][idx].astype(np.float32), "heading": heading[idx].astype(np.float32),
            "speed": traj.speed[:n][idx].astype(np.float32), "length": np.int32(n)}


def stack(refs: list[dict]) -> Reference:
    return Reference(**{k: jnp.asarray(np.stack([r[k] for r in refs])) for k in ("xy", "heading", "speed", "length")})


def random_keypoints(rng: np.random.Generator, path_length: float, speed: float = 10.0,
                     kink_prob: float = 0.3) -> np.ndarray:
    """A random keypoint polyline of about `path_length` metres: mostly gentle turns, sometimes kinks.
    Keypoints are spaced like lane-graph keypoints, further apart at higher speed."""
    pts = [np.zeros(2)]
    heading = rng.uniform(-np.pi, np.pi)
    total = 0.0
    while total < path_length:
        seg = rng.uniform(0.8, 2.5) * max(speed, 6.0)
        if rng.uniform() < kink_prob:
            heading += rng.choice([-1, 1]) * rng.uniform(np.pi / 8, np.pi / 3)  # junction turns, lane kinks
        else:
            heading += rng.normal(0.0, 0.25)
        pts.append(pts[-1] + seg * np.array([np.cos(heading), np.sin(heading)]))
        total += seg
    return np.stack(pts)


def random_reference(rng: np.random.Generator, horizon: int, dt: float = 0.1, v0: float | None = None,
                     min_len: int | None = None, curve_cap: bool = True) -> dict:
    """One padded random reference: planner interpolation of random keypoints, speeds in 0-25 m/s,
    slowed for bends as the planner does (`curve_cap`) or not."""
    n = int(rng.integers(min_len or max(20, horizon // 2), horizon + 1))
    duration = (n - 1) * dt
    v0 = float(rng.uniform(0.0, 25.0)) if v0 is None else float(v0)
    v_target = float(rng.uniform(0.0, 25.0)) if rng.uniform() > 0.1 else 0.0
    v_mean = max(0.5 * (v0 + v_target), 1.0)
    # Long enough never to run out at full speed (a sudden stop at the path's end is no test of
    # tracking); `stop_at_end` references brake to a stop on their own.
    path_length = max(v0, v_target, 1.0) * duration * rng.uniform(1.0, 1.3) + 5.0
    kp = random_keypoints(rng, path_length, v_mean)
    traj = keypoints_to_trajectory(kp, v0, max(v_target, 0.0), duration, dt, stop_at_end=rng.uniform() < 0.3,
                                   accel=float(rng.uniform(1.0, 4.0)), decel=float(rng.uniform(2.0, 6.0)),
                                   lateral_accel=VEHICLE_LATERAL_ACCEL if curve_cap else None)
    return pad_trajectory(traj, horizon)


def reference_set(seed: int, count: int, horizon: int, dt: float = 0.1, v0: float | None = None,
                  min_len: int | None = None, uncapped_share: float = 0.0) -> Reference:
    """`count` seeded references stacked on a leading axis (training pool or a held-out set); the
    last round(uncapped_share * count) ignore curvature in their speed profile."""
    rng = np.random.default_rng(seed)
    n_capped = count - int(round(uncapped_share * count))
    return stack([random_reference(rng, horizon, dt, v0, min_len, curve_cap=i < n_capped) for i in range(count)])


def add_noise(ref: Reference, key, sigma: float) -> Reference:
    """Gaussian noise on the planned positions (robustness test); headings/speeds kept."""
    noise = sigma * jax.random.normal(key, ref.xy.shape)
    return Reference(ref.xy + noise, ref.heading, ref.speed, ref.length)


def random_obstacles(key, ref: Reference, k: int, n_max: int | None = None) -> Obstacles:
    """Up to `k` circles beside the planned path (not on it): clearance from the centreline 1.2-4 m."""
    n_max = k if n_max is None else n_max
    k1, k2, k3, k4, k5 = jax.random.split(key, 5)
    n = jax.random.randint(k1, (), 0, n_max + 1)
    frame = jax.random.randint(k2, (k,), 0, jnp.maximum(ref.length, 1))
    radius = jax.random.uniform(k3, (k,), minval=0.3, maxval=1.5)
    side = jnp.where(jax.random.uniform(k4, (k,)) < 0.5, -1.0, 1.0)
    gap = jax.random.uniform(k5, (k,), minval=1.2, maxval=4.0)
    h = ref.heading[frame]
    normal = jnp.stack([-jnp.sin(h), jnp.cos(h)], axis=-1)
    xy = ref.xy[frame] + normal * (side * (gap + radius))[:, None]
    return Obstacles(xy.astype(jnp.float32), radius.astype(jnp.float32), jnp.arange(k) < n)

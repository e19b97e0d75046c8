"""Trajectory-tracking environment on the bicycle model: pure `reset` / `step`, vmapped by callers.

Observation (vehicle frame, history-aware): the planned frames t-tau_past .. t+tau_future as
(dx, dy, heading error, planned speed; or planned minus own speed with `relative_speed`), the
vehicle's own velocity over the last tau_past steps,
its speed, steering and previous (filtered) action, its parameters, and up to K obstacles as
(cos bearing, sin bearing, distance minus radius, present) - ignored beyond `obstacle_range`.
Action in [-1, 1]^2: steering change (or, in "direct" mode, the steering angle) and acceleration,
smoothed by A_t = alpha A_{t-1} + (1 - alpha) A_policy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp

from . import dynamics as dyn
from .references import Obstacles, Reference, no_obstacles


@dataclass(frozen=True)
class EnvConfig:
    limits: dyn.Limits = field(default_factory=dyn.Limits)
    tau_past: int = 5
    tau_future: int = 10
    history: bool = True  # past planned frames, velocity history, previous action
    action_mode: str = "delta"  # "delta": steering change; "direct": steering angle
    alpha: float = 0.2  # action filter; 0 = off
    n_obstacles: int = 4
    obstacle_range: float = 10.0
    # Reward: -(w_pos |p - p^| + w_vel |v - v^| + w_heading |phi - phi^|) - (w_steer |d delta| + w_accel |a|)
    w_pos: float = 1.0
    w_vel: float = 0.2
    w_heading: float = 0.5
    w_steer: float = 0.5
    w_accel: float = 0.01
    obstacle_eps: float = -0.05  # the obstacle term eps / L_o (negative: a penalty) when L_o < D
    obstacle_dist: float = 2.0  # D
    max_deviation: float = 5.0  # terminate beyond this position error (m)
    termination_penalty: float = -20.0
    reset_noise: float = 0.0  # scale of random initial offsets (training); 0 = start on the plan
    reset_noise_uniform: bool = False  # draw each episode's noise scale from U(0, reset_noise)
    # Planned speeds in the observation as v^ - v (what the speed loop needs, at the precision it
    # needs) rather than v^; the vehicle's own speed stays in the observation either way.
    relative_speed: bool = False
    # history=False normally drops the history slots; pad_history keeps the layout with those slots
    # zeroed, so variants with and without history share one observation size (vmapped training).
    pad_history: bool = False

    def __post_init__(self):
        if self.action_mode not in ("delta", "direct"):
            raise ValueError(f"action_mode must be 'delta' or 'direct', not {self.action_mode!r}")
        if not 0.0 <= self.alpha < 1.0:
            raise ValueError(f"alpha must be in [0, 1), not {self.alpha}")


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class State:
    obs: jax.Array
    reward: jax.Array
    done: jax.Array  # float 0/1
    metrics: dict
    info: dict  # "truncated": episode ended by the plan's end (bootstrap), not by failure
    vehicle: dyn.VehicleState
    ref: Reference
    obstacles: Obstacles
    t: jax.Array  # index of the planned frame the vehicle should be at now
    action: jax.Array  # (2,) last filtered action
    vel_hist: jax.Array  # (tau_past, 2) world velocities, newest last
    # The plan packed as (x, y, heading, speed) rows and padded so that rows t .. t + n_window - 1
    # are the observation's window at time t (clipping to the plan baked in): each step reads its
    # window as ONE contiguous slice instead of gathering three fields element by element.
    plan_rows: jax.Array  # (T + n_window - 1, 4)


def _history_slots(cfg: EnvConfig) -> bool:
    return cfg.history or cfg.pad_history


def obs_size(cfg: EnvConfig) -> int:
    hist = _history_slots(cfg)
    n_frames = cfg.tau_future + 1 + (cfg.tau_past if hist else 0)
    own = 2 + (2 + 2 * cfg.tau_past if hist else 0)
    return 4 * n_frames + own + 4 + 4 * cfg.n_obstacles


def wrap(a):
    """Angle into [-pi, pi] (round instead of a floating-point modulo: cheaper on the GPU)."""
    return a - (2 * jnp.pi) * jnp.round(a * (0.5 / jnp.pi))


def clearance(veh: dyn.VehicleState, obstacles: Obstacles) -> jax.Array:
    """Distance from the vehicle's circle (radius W/2) to each obstacle circle; +inf where masked."""
    d = jnp.linalg.norm(obstacles.xy - veh.xy, axis=-1) - obstacles.radius - 0.5 * veh.params[1]
    return jnp.where(obstacles.mask, d, jnp.inf)


def _window_offset(cfg: EnvConfig) -> int:
    return -cfg.tau_past if _history_slots(cfg) else 0


def _window_size(cfg: EnvConfig) -> int:
    return cfg.tau_future + 1 - _window_offset(cfg)


def _window(cfg: EnvConfig, ref: Reference, t):
    """The planned frames the observation shows (t - tau_past .. t + tau_future, clipped to the
    plan) as (xy, heading, speed); frame t sits at `_now_index`."""
    idx = jnp.clip(t + _window_offset(cfg) + jnp.arange(_window_size(cfg)), 0, ref.length - 1)
    return ref.xy[idx], ref.heading[idx], ref.speed[idx]


def plan_rows(cfg: EnvConfig, ref: Reference) -> jax.Array:
    """Row j = plan frame clip(j + offset, 0, length - 1) as (x, y, heading, speed), j < T + n - 1."""
    n = _window_size(cfg)
    idx = jnp.clip(jnp.arange(ref.horizon + n - 1) + _window_offset(cfg), 0, ref.length - 1)
    return jnp.concatenate([ref.xy[idx], ref.heading[idx, None], ref.speed[idx, None]], 1).astype(jnp.float32)


def _window_from_rows(cfg: EnvConfig, rows, ref: Reference, t):
    """`_window` read as one slice of `plan_rows` (equal to it for every t < T)."""
    # Past the plan's end (+ the window's lead) every row is its last frame, so any later start
    # reads the same rows; the cap keeps the slice inside the array.
    start = jnp.minimum(t, jnp.minimum(ref.length - 1 - _window_offset(cfg), ref.horizon - 1))
    win = jax.lax.dynamic_slice_in_dim(rows, start, _window_size(cfg))
    return win[:, :2], win[:, 2], win[:, 3]


def _now_index(cfg: EnvConfig) -> int:
    return cfg.tau_past if _history_slots(cfg) else 0


def _obstacle_terms(veh: dyn.VehicleState, obstacles: Obstacles, c, s):
    """Obstacles in the vehicle frame: (relative vector, its length, clearance; +inf where masked)."""
    o = obstacles.xy - veh.xy
    o_rel = jnp.stack([c * o[:, 0] + s * o[:, 1], -s * o[:, 0] + c * o[:, 1]], -1)
    norm = jnp.sqrt(o_rel[:, 0] * o_rel[:, 0] + o_rel[:, 1] * o_rel[:, 1])
    dist = norm - obstacles.radius - 0.5 * veh.params[1]
    return o_rel, norm, jnp.where(obstacles.mask, dist, jnp.inf)


def _observe(cfg: EnvConfig, veh: dyn.VehicleState, window, obstacle_terms, c, s, action, vel_hist):
    xy, heading, speed = window
    hist = _history_slots(cfg)
    d = xy - veh.xy
    speed = speed - veh.v if cfg.relative_speed else speed
    frames = jnp.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], wrap(heading - veh.phi), speed], 1)
    own = [veh.v[None], veh.delta[None]]
    if hist:
        vh = jnp.stack([c * vel_hist[:, 0] + s * vel_hist[:, 1], -s * vel_hist[:, 0] + c * vel_hist[:, 1]], -1)
        own += [action, vh.reshape(-1)]
    # Obstacles: bearing as (cos, sin) straight from the relative vector (no atan2 round trip).
    o_rel, norm, dist = obstacle_terms
    seen = dist < cfg.obstacle_range  # masked ones are +inf
    unit = o_rel / jnp.maximum(norm, 1e-6)[:, None]
    obst = jnp.where(seen[:, None], jnp.concatenate([unit, dist[:, None], jnp.ones_like(dist)[:, None]], 1),
                     jnp.array([0.0, 0.0, cfg.obstacle_range, 0.0], jnp.float32))
    out = jnp.concatenate([frames.reshape(-1), *own, veh.params, obst.reshape(-1)]).astype(jnp.float32)
    if hist and not cfg.history:  # padded layout: the history slots carry nothing
        out = out * jnp.asarray(_history_mask(cfg))
    return out


def observe(cfg: EnvConfig, veh: dyn.VehicleState, ref: Reference, obstacles: Obstacles, t, action, vel_hist):
    """The observation at plan frame index t (see the module docstring for its layout)."""
    c, s = jnp.cos(veh.phi), jnp.sin(veh.phi)
    return _observe(cfg, veh, _window(cfg, ref, t), _obstacle_terms(veh, obstacles, c, s), c, s, action, vel_hist)


def _history_mask(cfg: EnvConfig):
    """1 where a padded-layout observation carries a feature of the no-history variant."""
    import numpy as np

    m = np.ones(obs_size(cfg), np.float32)
    m[: 4 * cfg.tau_past] = 0.0  # past frames
    start = 4 * (cfg.tau_past + cfg.tau_future + 1) + 2
    m[start: start + 2 + 2 * cfg.tau_past] = 0.0  # previous action, velocity history
    return m


def initial_vehicle(ref: Reference, params, limits: dyn.Limits) -> dyn.VehicleState:
    """The plan's first frame, steering set to the plan's initial yaw rate."""
    n = ref.length
    i1 = jnp.minimum(1, n - 1)
    yaw_rate = wrap(ref.heading[i1] - ref.heading[0]) / limits.dt
    delta = dyn.steer_for_yaw_rate(yaw_rate, ref.speed[0], params, limits)
    if limits.max_lat_accel > 0:  # a plan may start in a bend beyond grip
        bound = dyn.grip_steer_bound(ref.speed[0], params, limits)
        delta = jnp.clip(delta, -bound, bound)
    return dyn.VehicleState(ref.xy[0, 0], ref.xy[0, 1], ref.heading[0], ref.speed[0], delta, params)


def reset(cfg: EnvConfig, key, ref: Reference, obstacles: Obstacles | None = None, params=None) -> State:
    params = dyn.random_params(key) if params is None else jnp.asarray(params, jnp.float32)
    obstacles = no_obstacles(cfg.n_obstacles) if obstacles is None else obstacles
    veh = initial_vehicle(ref, params, cfg.limits)
    if cfg.reset_noise > 0:
        scale = cfg.reset_noise
        if cfg.reset_noise_uniform:
            scale = scale * jax.random.uniform(jax.random.fold_in(key, 2))
        n = scale * jax.random.normal(jax.random.fold_in(key, 1), (4,)) * jnp.array([0.5, 0.5, 0.05, 1.0])
        veh = dyn.VehicleState(veh.x + n[0], veh.y + n[1], veh.phi + n[2], jnp.maximum(veh.v + n[3], 0.0),
                               veh.delta, params)
    vel_hist = jnp.broadcast_to(dyn.velocity(veh), (cfg.tau_past, 2))
    action = jnp.zeros(2, jnp.float32)
    t = jnp.zeros((), jnp.int32)
    obs = observe(cfg, veh, ref, obstacles, t, action, vel_hist)
    zero = jnp.zeros((), jnp.float32)
    metrics = {"pos_err": zero, "vel_err": zero, "clearance": jnp.min(clearance(veh, obstacles))}
    return State(obs, zero, zero, metrics, {"truncated": zero}, veh, ref, obstacles, t, action, vel_hist,
                 plan_rows(cfg, ref))


def controls(cfg: EnvConfig, veh: dyn.VehicleState, action):
    """Filtered action in [-1, 1]^2 -> (steering command, acceleration)."""
    lim = cfg.limits
    if cfg.action_mode == "delta":
        steer_cmd = veh.delta + action[0] * lim.max_steer_rate * lim.dt
    else:
        steer_cmd = action[0] * lim.max_steer
    accel = jnp.where(action[1] >= 0, action[1] * lim.max_accel, action[1] * lim.max_decel)
    return steer_cmd, accel


def step_controls(cfg: EnvConfig, state: State, steer_cmd, accel, action) -> State:
    """Advance by explicit controls (the classical baselines use this directly)."""
    veh, applied = dyn.step(state.vehicle, steer_cmd, accel, cfg.limits)
    ref = state.ref
    t = state.t + 1
    window = _window_from_rows(cfg, state.plan_rows, ref, t)
    now = _now_index(cfg)  # frame min(t, length - 1) of the plan
    c, s = jnp.cos(veh.phi), jnp.sin(veh.phi)
    dx, dy = window[0][now, 0] - veh.x, window[0][now, 1] - veh.y
    pos_err = jnp.sqrt(dx * dx + dy * dy)
    vel_err = jnp.abs(window[2][now] - veh.v)
    head_err = jnp.abs(wrap(window[1][now] - veh.phi))
    d_steer = jnp.abs(veh.delta - state.vehicle.delta)
    reward = -(cfg.w_pos * pos_err + cfg.w_vel * vel_err + cfg.w_heading * head_err) \
        - (cfg.w_steer * d_steer + cfg.w_accel * jnp.abs(applied))
    obstacle_terms = _obstacle_terms(veh, state.obstacles, c, s)
    clear = obstacle_terms[2]
    reward = reward + jnp.sum(jnp.where(clear < cfg.obstacle_dist, cfg.obstacle_eps / jnp.maximum(clear, 0.05), 0.0))
    failed = pos_err > cfg.max_deviation
    truncated = (t >= ref.length - 1) & ~failed
    reward = reward + jnp.where(failed, cfg.termination_penalty, 0.0)
    vel_hist = jnp.concatenate([state.vel_hist[1:], dyn.velocity(veh)[None]], axis=0)
    obs = _observe(cfg, veh, window, obstacle_terms, c, s, action, vel_hist)
    metrics = {"pos_err": pos_err, "vel_err": vel_err, "clearance": jnp.min(clear)}
    done = (failed | truncated).astype(jnp.float32)
    return State(obs, reward.astype(jnp.float32), done, metrics, {"truncated": truncated.astype(jnp.float32)},
                 veh, ref, state.obstacles, t, action, vel_hist, state.plan_rows)


def step(cfg: EnvConfig, state: State, action) -> State:
    """One policy step: filter, map to controls, integrate, observe, reward."""
    action = cfg.alpha * state.action + (1.0 - cfg.alpha) * jnp.clip(action, -1.0, 1.0)
    steer_cmd, accel = controls(cfg, state.vehicle, action)
    return step_controls(cfg, state, steer_cmd, accel, action)


def frame(state: State, accel=None) -> dict:
    """What a rollout records per step (executed state, controls, errors)."""
    v = state.vehicle
    return {"x": v.x, "y": v.y, "heading": v.phi, "speed": v.v, "steer": v.delta,
            "accel": jnp.zeros_like(v.v) if accel is None else accel,
            "pos_err": state.metrics["pos_err"], "vel_err": state.metrics["vel_err"],
            "clearance": state.metrics["clearance"]}


def rollout(cfg: EnvConfig, policy, state0: State, n_steps: int) -> dict:
    """Run `policy(obs) -> action` for n_steps from one state (no auto-reset); per-step frames."""

    def body(state, _):
        nxt = step(cfg, state, policy(state.obs))
        return nxt, frame(nxt, (nxt.vehicle.v - state.vehicle.v) / cfg.limits.dt)

    return jax.lax.scan(body, state0, None, length=n_steps)[1]

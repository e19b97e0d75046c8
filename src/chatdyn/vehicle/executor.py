"""Vehicle executor: every vehicle of many plans tracked in ONE jit-compiled, batched rollout.

Plans are padded to a few fixed shapes (frames to the next of 64/128/256/..., vehicles to the next
power of two >= 8, then to a multiple of the device count) so compiled rollouts are reused across
calls. The batch is split over the visible devices (chatdyn.parallel; one device: a mesh of one).
Each vehicle actor gains
`frames` = {"t", "x", "y", "heading", "speed", "steer", "accel"}: the executed bicycle-model
states, one per planned frame (frame 0 is the plan's first frame); `trajectory` stays as planned.

Two shipped TD3 policies share the work: the tracker (trained with a small termination penalty: the
closest tracking of plans a car can drive) and a beyond-grip policy (a large one: it never gives up
on a plan). A plan whose speeds ask for more lateral acceleration in its bends than the tyres give
(`metrics.plan_grip_demand` above `Limits.max_lat_accel`; the planner's own plans never do) goes to the
second, with a note saying so; the tracker would leave such a path rather than lag behind it.
"""

from __future__ import annotations

import copy
from functools import lru_cache, partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .. import parallel as par
from ..errors import PlanError
from ..rl import checkpoint as ckpt
from ..rl import normalize
from ..schema import ScenePlan
from . import baselines as B
from . import env as E
from .metrics import plan_grip_demand
from .references import pad_trajectory, stack

WEIGHTS = Path(__file__).parent / "weights" / "td3_tracker.msgpack"
BEYOND_GRIP_WEIGHTS = Path(__file__).parent / "weights" / "td3_beyond_grip.msgpack"
FRAME_BUCKETS = (64, 128, 256, 512, 1024, 2048, 4096)


def load_policy(path: str | Path = WEIGHTS) -> tuple[dict, dict]:
    """(params {"actor", "stats"}, meta) of a shipped weight file (msgpack + meta, no pickle)."""
    raw, meta = ckpt.load_params(path)
    stats = normalize.from_stored(raw["stats"])
    actor = jax.tree.map(jnp.asarray, raw["actor"])
    return {"actor": actor, "stats": stats}, meta


def save_policy(path: str | Path, params: dict, meta: dict) -> Path:
    flat = {"actor": params["actor"], "stats": normalize.to_stored(params["stats"])}
    return ckpt.save_params(path, flat, meta)


def vehicle_params(length: float, width: float) -> np.ndarray:
    """(L, W, l_f, l_r) from a plan actor's footprint; the wheelbase kept inside the trained range."""
    wheelbase = float(np.clip(length / 1.4, 1.6, 5.0))
    return np.array([length, width, 0.5 * wheelbase, 0.5 * wheelbase], np.float32)


def _bucket(n: int, buckets) -> int:
    for b in buckets:
        if n <= b:
            return b
    raise PlanError(f"a vehicle trajectory has {n} frames; at most {buckets[-1]} are supported")


def env_config(meta: dict | None) -> tuple[E.EnvConfig, tuple]:
    """The env a policy was trained in (from its meta), without training-time reset noise."""
    from .td3 import config_from_dict

    config = config_from_dict(meta["config"]) if meta else None
    env_cfg = config.env if config else E.EnvConfig()
    env_cfg = E.EnvConfig(**{**{f: getattr(env_cfg, f) for f in env_cfg.__dataclass_fields__}, "reset_noise": 0.0})
    return env_cfg, (tuple(config.actor_hidden) if config else ())


def rollout_fn(controller: str, env_cfg: E.EnvConfig, hidden: tuple, devices: int | None = 1):
    """One jitted batched rollout per controller/config/devices; shapes are padded so it rarely
    recompiles. With several `devices` (None = all visible) the batch, which must then be a
    multiple of their number, is split over them (each rolls out its share; no communication)."""
    return _rollout_fn(controller, env_cfg, hidden, tuple(par.devices(devices)))


@lru_cache(maxsize=16)
def _rollout_fn(controller: str, env_cfg: E.EnvConfig, hidden: tuple, devices: tuple):
    from .td3 import policy_fn

    mesh = par.make_mesh(list(devices))
    rep, rows = par.P(), par.P(par.DATA)

    def one(policy_params, ref, params, obstacles, n_steps):
        s0 = E.reset(env_cfg, jax.random.PRNGKey(0), ref, obstacles, params)
        if controller == "td3":
            fr = E.rollout(env_cfg, policy_fn(hidden, policy_params), s0, n_steps)
        else:
            fr = B.rollout_controller(env_cfg, B.CONTROLLERS[controller], s0, n_steps, B.tuned(controller))
        first = E.frame(s0)
        return jax.tree.map(lambda a, f: jnp.concatenate([f[None], a]), fr, first)

    @partial(jax.jit, static_argnums=4)
    def batched(policy_params, refs, params, obstacles, n_steps):
        """Frames (batch, n_steps + 1) of every reference; `obstacles` batched Obstacles or None."""
        par.check_divisible("the rollout batch", params.shape[0], mesh)
        if obstacles is None:
            local = lambda pp, r, p: jax.vmap(lambda r, p: one(pp, r, p, None, n_steps))(r, p)  # noqa: E731
            return par.data_parallel(local, mesh, (rep, rows, rows), rows)(policy_params, refs, params)
        local = lambda pp, r, p, o: jax.vmap(lambda r, p, o: one(pp, r, p, o, n_steps))(r, p, o)  # noqa: E731
        return par.data_parallel(local, mesh, (rep, rows, rows, rows), rows)(policy_params, refs, params, obstacles)

    return batched


def exceeds_grip(traj, limits) -> tuple[bool, float]:
    """(whether the planned trajectory asks for more than the grip, its peak demand in m/s^2)."""
    demand = plan_grip_demand(traj.x, traj.y, traj.heading, traj.speed)
    return limits.max_lat_accel > 0 and demand > limits.max_lat_accel, demand


def track_plans(plans: list[ScenePlan], params: dict | None = None, controller: str = "td3",
                meta: dict | None = None, devices: int | None = None,
                beyond_grip: tuple[dict, dict] | None = None) -> list[ScenePlan]:
    """Execute every vehicle of every plan; returns new plans (inputs untouched). Pedestrians are
    left as planned and each plan that has any gets a note saying they were not executed here.
    The batch is split over `devices` (a count; None = all visible, or the active default device).

    With the shipped policy (params None) vehicles whose plans exceed the grip are tracked by the
    shipped beyond-grip policy; `beyond_grip` = (params, meta) names another one for that."""
    if controller != "td3" and controller not in B.CONTROLLERS:
        raise PlanError(f"unknown vehicle controller {controller!r}; choose td3 or one of {sorted(B.CONTROLLERS)}")
    if controller == "td3" and params is None:
        params, meta = load_policy()
        if beyond_grip is None and BEYOND_GRIP_WEIGHTS.exists():
            beyond_grip = load_policy(BEYOND_GRIP_WEIGHTS)
    if controller == "td3" and meta is None:
        raise PlanError("track_plans: pass the policy's meta (its training config) together with params")
    env_cfg, hidden = env_config(meta)

    out = [copy.deepcopy(p) for p in plans]
    jobs = [(pi, ai, a) for pi, p in enumerate(out) for ai, a in enumerate(p.actors) if a.kind == "vehicle"]
    for p in out:
        peds = [a.id for a in p.actors if a.kind == "pedestrian"]
        if peds:
            p.notes.append(f"pedestrians {', '.join(peds)} not executed by the vehicle executor (kept as planned)")
    if not jobs:
        return out
    for pi, _, a in jobs:
        if len(a.trajectory) < 2:
            raise PlanError(f"plan {pi} actor {a.id}: trajectory needs at least 2 frames, has {len(a.trajectory)}")
        dt = out[pi].dt
        if abs(a.trajectory.dt - env_cfg.limits.dt) > 1e-6 or abs(dt - env_cfg.limits.dt) > 1e-6:
            raise PlanError(f"plan {pi} actor {a.id}: dt {a.trajectory.dt:g} s, the vehicle executor runs at "
                            f"{env_cfg.limits.dt:g} s")
    horizon = _bucket(max(len(a.trajectory) for _, _, a in jobs), FRAME_BUCKETS)
    groups = [(jobs, params if controller == "td3" else {}, env_cfg, hidden, "main")]
    if controller == "td3" and beyond_grip is not None:
        demand = [exceeds_grip(a.trajectory, env_cfg.limits) for _, _, a in jobs]
        if any(wide for wide, _ in demand):
            bg_cfg, bg_hidden = env_config(beyond_grip[1])
            groups = [([j for j, (w, _) in zip(jobs, demand) if not w], params, env_cfg, hidden, "main"),
                      ([j for j, (w, _) in zip(jobs, demand) if w], beyond_grip[0], bg_cfg, bg_hidden, "beyond_grip")]
            for (pi, _, a), (wide, peak) in zip(jobs, demand):
                if wide:
                    out[pi].notes.append(f"{a.id}: its planned speeds ask for up to {peak:.1f} m/s^2 of lateral "
                                         f"acceleration in bends, beyond the tyres' {env_cfg.limits.max_lat_accel:g} "
                                         "m/s^2: tracked by the beyond-grip policy, which runs wide and catches up")
    for group, policy_params, cfg, hid, role in groups:
        if not group:
            continue
        frames = _rollout_jobs(group, horizon, controller, policy_params, cfg, hid, devices)
        for j, (pi, ai, a) in enumerate(group):
            m = len(a.trajectory)
            f = {k: np.round(np.asarray(frames[k][j, :m], np.float64), 4).tolist()
                 for k in ("x", "y", "heading", "speed", "steer", "accel")}
            f["accel"][0] = 0.0
            a.frames = {"t": np.round(a.trajectory.t, 4).tolist(), **f}
            info = {"kind": "vehicle", "controller": controller,
                    "mean_pos_err": round(float(np.mean(frames["pos_err"][j, 1:m])), 4),
                    "mean_vel_err": round(float(np.mean(frames["vel_err"][j, 1:m])), 4)}
            if role != "main":
                info["policy"] = role
            a.extra = {**a.extra, "executor": info}
    return out


def _rollout_jobs(jobs, horizon, controller, policy_params, env_cfg, hidden, devices) -> dict:
    """Host frames (padded batch, horizon) of the vehicles of `jobs` in one batched rollout."""
    devs = par.devices(devices)
    n = par.padded_size(max(8, 1 << (len(jobs) - 1).bit_length()), len(devs))
    refs = [pad_trajectory(a.trajectory, horizon) for _, _, a in jobs]
    refs += [refs[0]] * (n - len(jobs))
    vparams = np.stack([vehicle_params(a.length, a.width) for _, _, a in jobs] + [vehicle_params(4.5, 1.8)] * (n - len(jobs)))
    fn = _rollout_fn(controller, env_cfg, hidden, tuple(devs))
    mesh = par.make_mesh(devs)
    policy = par.replicate(policy_params, mesh)
    refs, vparams = par.shard(stack(refs), mesh), par.shard(np.asarray(vparams), mesh)
    return par.to_host(fn(policy, refs, vparams, None, horizon - 1))

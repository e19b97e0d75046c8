"""CPU backend of the pedestrian executor: C MuJoCo physics, one small jitted JAX call per control step.

    rec = rollout_native(policy, paths, n_frames, key)   # paths (N, env.path_len, 2), padded as executor.rollout does

Same semantics as the executor's batched MJX rollout (executor._rollout_fn's `run`): the env's executor-mode
start (a reference frame chosen from the key, lifted out of the floor, turned to the path heading), PD targets
`act_mid + act_half * action_scale * clip(a)` (humanoid.pd_action_map), `substeps` physics steps per control step
with the qvel clip after each one, the blow-up freeze and `fell` as the env computes them. Only the observation, normalisation
and policy MLP run in JAX, batched over pedestrians, so a cold call compiles one small function instead of
the MJX physics (about a minute of XLA time on a 2-core CPU).

Differences between C MuJoCo and MJX:
* C MuJoCo resets a simulation whose qpos/qvel/qacc goes bad (NaN or > 1e10) to the model's default pose;
  MJX lets the NaN through and the env freezes the last good state. Auto-reset is disabled here so the env's
  rule applies unchanged; the BADQ* warning counters are checked as well, for safety.
* C MuJoCo runs float64, MJX float32: records are cast to float32 and the observation is computed in float32
  from float32 copies of the state, as the env does. Contact-free steps agree to ~1e-6.
* Box-plane contacts (the feet) differ by design and are NOT emulated: MJX keeps only the box corners within
  1 mm of the deepest one (mjx collision_convex.plane_convex), C MuJoCo every penetrating corner. A tilted
  foot touching down gets one contact in MJX and two in C, so open-loop trajectories part from the first
  foot contact on (tens of mm after 0.5 s); closed-loop following error is what the tests compare.
* The line searches differ: at 2 iterations C MuJoCo's CG lets the feet sink about twice as deep as MJX's
  (PD replay of the clips, p99 penetration 119 vs 63 mm; eval/results/pedestrian_runs.md, session 22), at 4
  43 mm. So this backend runs at least NATIVE_MIN_LS_ITERATIONS line-search iterations, whatever the policy
  trained with (the model's own setting is 4: only reduced-physics configs change).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from chatdyn.errors import ChatDynError, PlanError
from chatdyn.pedestrian import features as Fe
from chatdyn.pedestrian import humanoid as H
from chatdyn.pedestrian.env import (PHYSICS_FIELDS, EnvConfig, advance_reference_clock, body_velocities, physics_model,
                                   start_frame_index, start_speed, start_velocity_scale)

NATIVE_MIN_LS_ITERATIONS = 4  # see the module doc: fewer let C MuJoCo's contacts go softer than MJX's

_BAD_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADQVEL,
                 mujoco.mjtWarning.mjWARN_BADQACC)


@dataclass(frozen=True)
class NativeEnv:
    """What PedestrianEnv derives from an EnvConfig, without building MJX (which costs device work)."""

    cfg: EnvConfig
    mj_model: mujoco.MjModel
    substeps: int
    path_len: int
    obs_size: int
    action_size: int
    act_mid: np.ndarray  # (nu,) float32
    act_half: np.ndarray
    qvel_limit: np.ndarray  # (nv,) float32, inf where disabled
    ref_qpos: np.ndarray  # (F, 35) float32: the executor's reference starts
    ref_qvel: np.ndarray


def mj_model_for(cfg: EnvConfig) -> mujoco.MjModel:
    """Our humanoid with the env's physics overrides, and C MuJoCo's auto-reset off (see module doc)."""
    return _mj_model(tuple(getattr(cfg, f) for f in PHYSICS_FIELDS))


@lru_cache(maxsize=8)
def _mj_model(physics: tuple) -> mujoco.MjModel:
    m = physics_model(EnvConfig(**dict(zip(PHYSICS_FIELDS, physics))))
    m.opt.ls_iterations = max(int(m.opt.ls_iterations), NATIVE_MIN_LS_ITERATIONS)
    m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_AUTORESET)
    return m


@lru_cache(maxsize=1)
def _reference_library():
    from chatdyn.pedestrian.executor import start_library

    lib = start_library()
    return np.asarray(lib.qpos, np.float32), np.asarray(lib.qvel, np.float32)


@lru_cache(maxsize=16)
def native_env(cfg: EnvConfig) -> NativeEnv:
    """The native counterpart of PedestrianEnv(executor.start_library(), cfg) (cfg: a rollout config)."""
    m = mj_model_for(cfg)
    substeps = int(round(1.0 / (cfg.control_hz * m.opt.timestep)))
    if substeps < 1 or abs(substeps * m.opt.timestep * cfg.control_hz - 1) > 1e-3:
        raise ValueError(f"timestep {m.opt.timestep} does not divide the control period")
    lo, hi = m.actuator_ctrlrange.T
    off, half = H.pd_action_map(cfg.pd_offset, lo, hi)
    lim = np.concatenate([np.full(3, cfg.max_root_lin_vel), np.full(3, cfg.max_root_ang_vel),
                          np.full(m.nv - 6, cfg.max_joint_vel)]).astype(np.float32)
    ref_qpos, ref_qvel = _reference_library()
    return NativeEnv(
        cfg=cfg, mj_model=m, substeps=substeps,
        path_len=cfg.episode_steps + cfg.traj_points * cfg.traj_stride + 2,
        obs_size=Fe.PROPRIO_SIZE + 2 * cfg.traj_points + cfg.task_slots + cfg.task_kinds,
        action_size=int(m.nu), act_mid=off, act_half=half,
        qvel_limit=np.where(lim > 0, lim, np.inf).astype(np.float32), ref_qpos=ref_qpos, ref_qvel=ref_qvel)


# -- start states ------------------------------------------------------------------------------------
def _frame_key(key):
    # the key path of env.reset -> _init_pose: split(key, 3)[0], then split(., 5)[0] picks the frame
    return jax.random.split(jax.random.split(key, 3)[0], 5)[0]


@lru_cache(maxsize=8)
def _frame_index_fn(num_frames: int):
    return jax.jit(jax.vmap(lambda key: jax.random.randint(_frame_key(key), (), 0, num_frames)))


@lru_cache(maxsize=8)
def _matched_frame_index_fn(margin: float, control_hz: float):
    """env.reset's draw under EnvConfig.start_frame_match: (keys, library qvel, paths) -> frames, in jax as there."""
    def one(key, ref_qvel, path):
        frame_speed = jnp.linalg.norm(ref_qvel[:, :2], axis=-1)
        return start_frame_index(_frame_key(key), frame_speed, start_speed(path, control_hz), margin)

    return jax.jit(jax.vmap(one, in_axes=(0, None, 0)))


def _heading_np(q: np.ndarray) -> float:
    """Fe.heading for one wxyz quaternion, in numpy."""
    w, x, y, z = q / np.linalg.norm(q)
    return float(np.arctan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z)))


def _quat_mul_np(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def start_states(env: NativeEnv, paths: np.ndarray, keys: jax.Array) -> tuple[np.ndarray, np.ndarray]:
    """qpos (N, nq), qvel (N, nv) of env.reset(key, path) in executor mode (no fallen or perturbed starts)."""
    from chatdyn.pedestrian.motion.library import lowest_geom_z

    if env.cfg.fallen_init_prob > 0 or env.cfg.perturb_init_prob > 0 or env.cfg.init_sampling != "frame":
        raise ChatDynError("native pedestrian rollout: only executor starts (fallen/perturb_init_prob = 0, "
                           "init_sampling 'frame')")
    if env.cfg.start_frame_match > 0:
        draw = _matched_frame_index_fn(float(env.cfg.start_frame_match), float(env.cfg.control_hz))
        idx = np.asarray(draw(keys, env.ref_qvel, np.asarray(paths, np.float32)))
    else:
        idx = np.asarray(_frame_index_fn(env.ref_qpos.shape[0])(keys))
    qpos = env.ref_qpos[idx].astype(np.float64)
    qvel = env.ref_qvel[idx].astype(np.float64)
    qpos[:, :2] = 0.0
    qpos[:, 2] += np.maximum(0.0, -lowest_geom_z(qpos))  # lift reference poses out of the floor only
    stride = min(env.cfg.traj_stride, paths.shape[1] - 1)
    for i, path in enumerate(np.asarray(paths, np.float64)):
        yaw = _heading_np(qpos[i, 3:7])
        ahead = path[stride] - path[0]
        want = np.arctan2(ahead[1], ahead[0]) if np.linalg.norm(ahead) > 1e-3 else yaw
        dq = np.array([np.cos((want - yaw) / 2), 0.0, 0.0, np.sin((want - yaw) / 2)])
        qpos[i, 3:7] = _quat_mul_np(dq, qpos[i, 3:7])
        qpos[i, :2] = path[0]
        c, s = np.cos(want - yaw), np.sin(want - yaw)
        qvel[i, :3] = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ qvel[i, :3]
    qvel *= start_velocity_scale(np.asarray(paths, np.float64), qvel, env.cfg, np)
    return qpos, qvel


# -- observation + policy ---------------------------------------------------------------------------
@lru_cache(maxsize=8)
def _act_fn(hidden: tuple[int, ...], action_size: int, traj_points: int, traj_stride: int, task_size: int,
            low_key: tuple | None = None, max_lead: float = 0.0, activation: str = "relu"):
    """jit(params, stats, xpos, xquat, cvel, root_com, paths, clock, first) -> (policy mean actions (B, nu),
    observations, clock): the env's _observe on the MjData arrays (world body included, as in mjx.Data),
    normalised, through the MLP. `clock` (B,) is each pedestrian's observed-path frame, advanced here as
    PedestrianEnv.step advances it (unless `first`: frame 0 is observed at 0)."""
    from chatdyn.pedestrian.executor import make_actor

    actor = make_actor(hidden, action_size, low_key, activation)

    def observe(xpos, xquat, cvel, root_com, path, t):
        # subtree_com row 1 is all body_velocities reads; the namespace stands in for mjx.Data
        lin, ang = body_velocities(SimpleNamespace(cvel=cvel, xpos=xpos, subtree_com=jnp.stack([root_com] * 2)))
        prop = Fe.proprioception(xpos[1:], xquat[1:], lin, ang)
        idx = t + traj_stride * (1 + jnp.arange(traj_points))
        pts = path[jnp.clip(idx, 0, path.shape[0] - 1)] - xpos[1, :2]
        pts = Fe.to_heading_2d(pts, Fe.heading(xquat[1])).reshape(-1)
        return jnp.concatenate([prop, pts, jnp.zeros(task_size)])  # task slots and mask: zeros, as in reset

    @jax.jit
    def act(params, stats, xpos, xquat, cvel, root_com, paths, clock, first):
        nxt = advance_reference_clock(clock, paths, xpos[:, 1, :2], max_lead) if max_lead > 0 else clock + 1
        clock = jnp.where(first, clock, nxt)
        obs = jax.vmap(observe)(xpos, xquat, cvel, root_com, paths, clock)
        return actor(params, stats, obs), obs, clock

    return act


# -- physics ----------------------------------------------------------------------------------------
def _bad_count(d: mujoco.MjData) -> int:
    return sum(int(d.warning[w].number) for w in _BAD_WARNINGS)


def control_step(env: NativeEnv, d: mujoco.MjData, backup: mujoco.MjData, target: np.ndarray) -> bool:
    """env.step's physics on one MjData: PD targets held for `substeps` clipped physics steps; a blown-up
    result (non-finite, |qvel| > blowup_qvel, or a C MuJoCo BADQ* warning) is replaced by the state before
    the step. Returns whether it blew up."""
    m, cfg, lim = env.mj_model, env.cfg, env.qvel_limit
    mujoco.mj_copyData(backup, m, d)
    warned = _bad_count(d)
    d.ctrl[:] = target
    for _ in range(env.substeps):
        mujoco.mj_step(m, d)
        v = d.qvel
        v[2] = min(v[2], cfg.max_root_up_vel)
        np.clip(v, -lim, lim, out=v)
    bad = (not np.isfinite(d.qpos).all() or not np.isfinite(d.qvel).all()
           or np.abs(d.qvel).max() > cfg.blowup_qvel or _bad_count(d) != warned)
    if bad:
        mujoco.mj_copyData(d, m, backup)
    return bool(bad)


def _fallen(cfg: EnvConfig, d: mujoco.MjData) -> bool:
    return bool(d.xpos[3, 2] < np.float32(cfg.fall_head_height) or d.xpos[1, 2] < np.float32(cfg.fall_pelvis_height))


def _per_pedestrian_keys(key, n: int) -> jax.Array:
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        return key if key.ndim == 1 else jax.random.split(key, n)
    if key.shape == (2,):
        return jax.random.split(key, n)
    if key.shape == (n, 2):
        return key
    raise ChatDynError(f"native pedestrian rollout: key must be one PRNG key or {n} of them, got shape {key.shape}")


def rollout_native(policy, paths, n_frames: int, key) -> dict:
    """The executor's batched rollout on C MuJoCo: paths (N, path_len, 2) padded as executor.rollout pads them.

    `key` is one PRNG key (split into N, which equals executor.rollout's split over its padded batch, since
    jax's threefry split is partitionable) or N keys. Returns float32 qpos, qvel, xpos (15 bodies), xquat and
    bool fell, each (N, n_frames, ...); frame 0 is the start state."""
    return _rollout(policy, paths, n_frames, key)[0]


def _rollout(policy, paths, n_frames: int, key) -> tuple[dict, np.ndarray]:
    """rollout_native's record and the per-frame blow-up marks (N, n_frames) bool."""
    from chatdyn.pedestrian.executor import _check_policy, rollout_env_config

    n_frames = int(n_frames)
    if n_frames < 1:
        raise PlanError(f"native pedestrian rollout: n_frames must be >= 1, got {n_frames}")
    env = native_env(rollout_env_config(policy.env_config, n_frames))
    _check_policy(policy, env)
    paths = np.asarray(paths, np.float32)
    if paths.ndim != 3 or paths.shape[1:] != (env.path_len, 2) or paths.shape[0] < 1 or not np.isfinite(paths).all():
        raise PlanError(f"native pedestrian rollout: expected finite paths (N, {env.path_len}, 2) for "
                        f"{n_frames} frames, got {paths.shape}")
    n = paths.shape[0]
    keys = _per_pedestrian_keys(key, n)
    m, cfg = env.mj_model, env.cfg
    qpos0, qvel0 = start_states(env, paths, keys)
    datas, backups = [mujoco.MjData(m) for _ in range(n)], [mujoco.MjData(m) for _ in range(n)]
    for d, q, v in zip(datas, qpos0, qvel0):
        d.qpos[:], d.qvel[:], d.ctrl[:] = q, v, q[7:]
        mujoco.mj_forward(m, d)

    # batch padded to a power of two so a scene of 3 and one of 4 share the compiled policy call
    b = 1 << (n - 1).bit_length()
    act = _act_fn(policy.hidden, env.action_size, cfg.traj_points, cfg.traj_stride, cfg.task_slots + cfg.task_kinds,
                  policy.low_key, cfg.max_lead, policy.activation)
    path_dev = jnp.asarray(np.concatenate([paths, np.repeat(paths[:1], b - n, 0)]))
    nb = m.nbody
    xpos, xquat = np.zeros((b, nb, 3), np.float32), np.zeros((b, nb, 4), np.float32)
    cvel, com = np.zeros((b, nb, 6), np.float32), np.zeros((b, 3), np.float32)

    rec = {"qpos": np.zeros((n, n_frames, m.nq), np.float32), "qvel": np.zeros((n, n_frames, m.nv), np.float32),
           "xpos": np.zeros((n, n_frames, nb - 1, 3), np.float32),
           "xquat": np.zeros((n, n_frames, nb - 1, 4), np.float32),
           "fell": np.zeros((n, n_frames), bool)}
    blown = np.zeros((n, n_frames), bool)

    def record(t: int) -> None:
        for i, d in enumerate(datas):
            rec["qpos"][i, t], rec["qvel"][i, t] = d.qpos, d.qvel
            rec["xpos"][i, t], rec["xquat"][i, t] = d.xpos[1:], d.xquat[1:]
            if t > 0:  # frame 0 is never a fall, as in the MJX record
                rec["fell"][i, t] = _fallen(cfg, d)

    record(0)
    scale = np.float32(cfg.action_scale)
    clock = jnp.zeros(b, jnp.int32)  # as PedestrianEnv: the frame index, or with max_lead the waiting clock
    for t in range(n_frames - 1):
        for i, d in enumerate(datas + [datas[0]] * (b - n)):
            xpos[i], xquat[i], cvel[i], com[i] = d.xpos, d.xquat, d.cvel, d.subtree_com[1]
        a, _, clock = act(policy.tree(), policy.obs_stats, xpos, xquat, cvel, com, path_dev, clock, np.bool_(t == 0))
        target = env.act_mid + env.act_half * scale * np.clip(np.asarray(a)[:n], -1.0, 1.0)
        for i, d in enumerate(datas):
            blown[i, t + 1] = control_step(env, d, backups[i], target[i])
        record(t + 1)
    return rec, blown


__all__ = ["NativeEnv", "native_env", "mj_model_for", "start_states", "control_step", "rollout_native"]

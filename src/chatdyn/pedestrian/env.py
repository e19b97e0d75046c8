"""MJX trajectory-following environment for our humanoid: pure `reset(key)` and `step(state, a)`.

One env instance is a closure over a compiled model and a motion library; the caller vmaps
`reset`/`step` over a batch. Control runs at `control_hz`; each control step runs
`substeps` physics steps of the model's timestep with the PD targets held.

Stability (MJX runs few Newton iterations for speed):
* starts never put a geom into the floor (fallen poses are placed by their lowest geom point);
* after every physics step qvel is clipped to bounds well above anything in the reference clips
  (`max_root_lin_vel`, `max_root_ang_vel`, `max_joint_vel`): a recovery for a solver step that
  did not converge, which otherwise shows up as a body launched metres into the air;
* a state that still goes non-finite (or |qvel| > `blowup_qvel`) is replaced by the last good
  one, its episode ends (`done`), and `metrics["blown_up"]` counts it, so the trainer resets it
  and no NaN reaches rewards, statistics or losses.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field, replace

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from chatdyn.pedestrian import features as Fe
from chatdyn.pedestrian import humanoid as H
from chatdyn.pedestrian.motion.library import MotionLibrary, sampling_weights


@dataclass(frozen=True)
class EnvConfig:
    control_hz: float = 30.0
    episode_steps: int = 300  # 10 s
    traj_points: int = 10  # K future points in the observation
    traj_stride: int = 6  # control steps between them (0.2 s)
    task_slots: int = 16  # part 2 fills these (interaction tasks); zeros + mask now
    task_kinds: int = 4
    max_speed: float = 3.0
    stop_prob: float = 0.2  # chance that a path segment is a stop
    mean_segment_s: float = 2.0
    max_yaw_rate: float = 1.2  # rad/s
    fall_head_height: float = 0.45
    fall_pelvis_height: float = 0.25
    max_deviation: float = 2.0
    fallen_init_prob: float = 0.1
    perturb_init_prob: float = 0.2
    recover_grace_steps: int = 90  # fallen starts get 3 s before falls end an episode
    action_scale: float = 1.0
    # physics overrides (0: the model's, assets/humanoid.xml); see physics_model
    solver: str = ""  # "newton" or "cg" ("": the model's, Newton)
    solver_iterations: int = 0
    ls_iterations: int = 0
    timestep: float = 0.0  # must divide the control period
    eulerdamp: bool = True  # False: Euler without implicit joint damping (True: as the model has it)
    # "elliptic": isotropic friction. The model's pyramidal cone grips 29 % less along the world's diagonals than
    # along its axes (the pyramid's square section), and a pedestrian put down standing within ~5 deg of a
    # diagonal fell on half its start frames with the policy 2441 (session 34). MJX has no condim-1 contacts under
    # an elliptic cone, so the frictionless limb contacts become condim 3 too. "": the model's (pyramidal)
    friction_cone: str = ""
    # qvel clipping after every physics step (0 disables). The reference clips peak at 4.0 m/s root
    # speed, 1.3 m/s upwards, 4.7 rad/s root and 13 rad/s hinge rates; falling 1 m ends at 4.4 m/s.
    max_root_lin_vel: float = 10.0
    max_root_up_vel: float = 4.0  # upwards only: a launch is what an unconverged contact solve produces
    max_root_ang_vel: float = 20.0
    max_joint_vel: float = 30.0
    blowup_qvel: float = 1e3
    fallen_clearance: float = 0.03  # fallen starts: lowest geom point this high above the floor
    # share of training episodes that follow a path from the planner's pedestrian plans (the env's
    # path_pool, see plan_paths.py) instead of a random smooth path; ignored without a pool
    plan_path_prob: float = 0.25
    # Executor only (0 = off, as in training): the observed path waits while its point of the moment
    # is more than this far from the pelvis, so a humanoid that cannot keep up with a plan (a run near
    # the top of the speed range) sees targets within the lead it was trained on (episodes end at
    # max_deviation) instead of ones ever further away, which it answers by falling.
    max_lead: float = 0.0
    # reference-state initialisation: "frame" = every library frame alike (mostly slow walks), "clip"
    # = every clip alike (runs as likely as walks; pairs with the trainer's expert_sampling="clip"),
    # "mixed" = half of each.
    # The executor always starts from "frame" draws of its own start clips.
    init_sampling: str = "frame"
    # the PD action space (humanoid.pd_action_map): "range" = the joint ranges' middles (every policy
    # trained up to session 10), "pose" = a relaxed standing pose at action 0
    pd_offset: str = "range"
    # Executor only (1 = off, as in training): a path that starts at rest (start_velocity_scale) starts
    # from its reference frame with this share of the frame's velocities. The start frames are walks;
    # at full speed a pedestrian meant to stand lurched ~0.45 m and fell more often (see
    # executor.REST_START_VEL_SCALE).
    rest_start_vel_scale: float = 1.0
    # Executor only (1, 1 = off, as in training): a path that does not start at rest starts with its frame's
    # velocities scaled by the path's start speed over the frame's root speed, clipped to [min, max]. The
    # start frames are walks at 0.82-1.84 m/s; a path starting at 2.5 m/s otherwise begins ~1 m/s too slow
    # and the humanoid lags for its first seconds (see executor.START_VEL_SCALE).
    start_vel_scale_min: float = 1.0
    start_vel_scale_max: float = 1.0
    # Training: a random path's start speed. "random" = its first segment's target, drawn apart from the start
    # frame (a run frame may start a standing path, a walk frame a 3 m/s one); "frame" = the start frame's root
    # speed (fallen starts: at rest), from which the path eases to its first target like any change of speed,
    # so a running start meets a path it can hold; "mixed" = either, half of the resets each (the executor's
    # walking starts meet fast paths, which "frame" alone never shows). The executor's paths are given
    # (start_frame_match).
    path_start_speed: str = "random"
    # Training, with path_start_speed "frame" (or mixed's "frame" half): the path's first segment holds the start
    # frame's speed (its target, never a stop) instead of easing to a new draw, so a running start meets a path
    # that runs on for ~mean_segment_s, as the executor's speed-matched starts do. Off, a run start's path
    # slowed toward a mean 1.2 m/s target at once, and sustained runs from run starts were rare in training.
    hold_start_speed: bool = False
    # Executor only (0 = off, as in training): draw the start frame among the library frames whose root speed
    # is within this many m/s of the path's start speed (start_speed; the nearest frames if none is), not from
    # all of them, so that a fast path starts from a run. Pairs with a policy trained with path_start_speed="frame".
    start_frame_match: float = 0.0
    # Training library only (make_env without a library): each default clip is also played at these speeds
    # (motion.format.time_scaled; e.g. 0.8,1.25), for the discriminator's windows and the starts. The shared
    # clips have no motion between 1.8 and 2.8 m/s (walks <= 1.8, jog 2.8, runs 3.5), where paths go.
    clip_time_scales: tuple[float, ...] = ()
    # Training (0 = off): reference-state starts only from library frames whose root speed is at most this (m/s).
    # With clip_time_scales 1.25 the runs start at 4.4 m/s, beyond max_speed; with hold_start_speed their paths hold
    # that speed, and the export 1993 (shipped then) fell from 67-89 % of such starts within 1.8 s (session 26
    # probe), a quarter of the "frame" starts spent on speeds no path asks for.
    init_max_speed: float = 0.0
    # Imitation task only (imitation.py): an episode ends when the mean body distance to the reference frame
    # exceeds this (m; PHC trains with 0.25 and counts a clip failed at 0.5).
    imitation_max_error: float = 0.25


def env_config_from_dict(d: dict) -> EnvConfig:
    """An EnvConfig back from its JSON form (a checkpoint's or a weight file's): lists back to tuples, since the
    config is hashed (compiled rollouts are cached by it); unknown keys are ignored, missing ones default."""
    fields = EnvConfig.__dataclass_fields__
    return EnvConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in fields})


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class State:
    pipeline_state: mjx.Data
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    metrics: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)


def body_velocities(d: mjx.Data) -> tuple[jax.Array, jax.Array]:
    """World linear and angular velocity of each body origin (15, 3) from MuJoCo's com-based cvel."""
    ang = d.cvel[1:, :3]
    lin_com = d.cvel[1:, 3:]
    # cvel is expressed at the subtree centre of mass of the root body
    offset = d.xpos[1:] - d.subtree_com[1]
    return lin_com + jnp.cross(ang, offset), ang


REST_SPEED = 0.3  # m/s: a path slower than this over its first REST_FRAMES frames starts at rest
REST_FRAMES = 10  # 1/3 s at 30 Hz


def start_velocity_scale(path, qvel, cfg: EnvConfig, xp=jnp):
    """The factor on an executor start frame's velocities qvel (..., nv) for its path (..., L, 2), shape (..., 1):
    rest_start_vel_scale where the path starts at rest (slower than REST_SPEED over its first REST_FRAMES
    frames), else the path's speed over those frames divided by the frame's root speed, clipped to
    [start_vel_scale_min, start_vel_scale_max]. All three at 1 (the defaults) give exactly 1."""
    speed = start_speed(path, cfg.control_hz, xp)
    frame_speed = xp.maximum(xp.linalg.norm(qvel[..., :2], axis=-1), 1e-3)
    moving = xp.clip(speed / frame_speed, cfg.start_vel_scale_min, cfg.start_vel_scale_max)
    scale = xp.where(speed < REST_SPEED, cfg.rest_start_vel_scale, moving)
    return scale[..., None]


def start_speed(path, control_hz: float, xp=jnp):
    """A path's (..., L, 2) at control_hz start speed (...,), m/s: its mean over the first REST_FRAMES steps."""
    k = min(REST_FRAMES, path.shape[-2] - 1)
    return xp.linalg.norm(path[..., k, :] - path[..., 0, :], axis=-1) * control_hz / k


def start_frame_index(key: jax.Array, frame_speed: jax.Array, speed: jax.Array, margin: float) -> jax.Array:
    """A library frame drawn uniformly among those whose root speed (frame_speed (F,)) is within `margin`
    of `speed`, or the nearest ones when none is (EnvConfig.start_frame_match)."""
    gap = jnp.abs(frame_speed - speed)
    near = gap <= jnp.maximum(margin, jnp.min(gap) + 1e-6)
    return jax.random.categorical(key, jnp.where(near, 0.0, -jnp.inf))


def where_batch(pred: jax.Array, a: jax.Array, b) -> jax.Array:
    """jnp.where(pred, a, b) with pred of the batch's leading shape, broadcast over a's other axes."""
    return jnp.where(pred.reshape(pred.shape + (1,) * (a.ndim - pred.ndim)), a, b)


def select_data(pred: jax.Array, if_true: mjx.Data, if_false: mjx.Data) -> mjx.Data:
    """where(pred, if_true, if_false) over the public fields of (batched) physics data; pred has the
    batch shape. The solver's internals (`_impl`: constraint Jacobian, mass matrix, contacts, 70 % of the
    bytes) come from if_false: every step recomputes them from the public fields, so selecting them as
    well would only move memory on every control step."""
    public = jax.tree_util.tree_map(lambda a, b: where_batch(pred, a, b), if_true.replace(_impl=None),
                                    if_false.replace(_impl=None))
    return public.replace(_impl=if_false._impl)


def select_state(pred: jax.Array, if_true: State, if_false: State) -> State:
    """select_data's where over (batched) env states: every field, the physics data by select_data."""
    rest = jax.tree_util.tree_map(lambda a, b: where_batch(pred, a, b), replace(if_true, pipeline_state=None),
                                  replace(if_false, pipeline_state=None))
    return replace(rest, pipeline_state=select_data(pred, if_true.pipeline_state, if_false.pipeline_state))


def path_len_of(cfg: EnvConfig) -> int:
    """Points of an episode's path: every control step plus the observation's look-ahead."""
    return cfg.episode_steps + cfg.traj_points * cfg.traj_stride + 2


def random_path(key: jax.Array, cfg: EnvConfig, n: int, dt: float,
                v_start: jax.Array | None = None, hold_start: bool = False) -> tuple[jax.Array, jax.Array]:
    """A smooth random path (n, 2) starting at the origin heading +x, and its speeds (n,).

    Piecewise-constant speed and yaw-rate targets (segments ~mean_segment_s long, some of them
    stops), each followed through a first-order lag so that speed and heading change smoothly. The
    path starts at its first target speed, or at `v_start` (m/s) when given (NaN: the first target too);
    `hold_start` makes a given v_start the first segment's target as well (not a stop).
    """
    k_seg, k_speed, k_yaw, k_stop, k0 = jax.random.split(key, 5)
    change = jax.random.uniform(k_seg, (n,)) < dt / cfg.mean_segment_s
    seg = jnp.cumsum(change)
    speed_tgt = jax.random.uniform(k_speed, (n,), minval=0.0, maxval=cfg.max_speed)[seg]
    stop = (jax.random.uniform(k_stop, (n,)) < cfg.stop_prob)[seg]
    speed_tgt = jnp.where(stop, 0.0, speed_tgt)
    yaw_tgt = jax.random.uniform(k_yaw, (n,), minval=-cfg.max_yaw_rate, maxval=cfg.max_yaw_rate)[seg]
    yaw_tgt = jnp.where(jax.random.uniform(k0, (n,))[seg] < 0.3, 0.0, yaw_tgt)  # many straight parts
    alpha = dt / 0.8

    def body(carry, inp):
        v, w, yaw, p = carry
        vt, wt = inp
        v = v + alpha * (vt - v)
        w = w + alpha * (wt - w)
        yaw = yaw + w * dt
        p = p + v * dt * jnp.array([jnp.cos(yaw), jnp.sin(yaw)])
        return (v, w, yaw, p), (p, v)

    v0 = speed_tgt[0] if v_start is None else jnp.asarray(v_start, speed_tgt.dtype)
    if v_start is not None and hold_start:
        speed_tgt = jnp.where((seg == seg[0]) & ~jnp.isnan(v0), v0, speed_tgt)
    v0 = jnp.where(jnp.isnan(v0), speed_tgt[0], v0)
    init = (v0, 0.0, 0.0, jnp.zeros(2))
    _, (pts, speeds) = jax.lax.scan(body, init, (speed_tgt, yaw_tgt))
    return jnp.concatenate([jnp.zeros((1, 2)), pts[:-1]]), jnp.concatenate([v0[None], speeds[:-1]])


def advance_reference_clock(t_ref: jax.Array, path: jax.Array, root_xy: jax.Array, max_lead: float) -> jax.Array:
    """The observed path's next frame index: one on, unless that point is more than `max_lead` from
    the pelvis (then it waits). Works on one env or, broadcast, on a batch (t_ref (B,), path (B, L, 2))."""
    nxt = t_ref + 1
    idx = jnp.clip(nxt, 0, path.shape[-2] - 1)
    point = jnp.take_along_axis(path, idx[..., None, None].astype(jnp.int32), axis=-2)[..., 0, :]
    return jnp.where(jnp.linalg.norm(point - root_xy, axis=-1) > max_lead, t_ref, nxt)


# what physics_model reads
PHYSICS_FIELDS = ("solver", "solver_iterations", "ls_iterations", "timestep", "eulerdamp", "friction_cone")


def physics_model(cfg: EnvConfig, base: mujoco.MjModel | None = None) -> mujoco.MjModel:
    """A copy of our humanoid (or `base`) with the config's physics overrides; both backends use it."""
    m = copy.copy(base if base is not None else H.model())
    if cfg.solver:
        solvers = {"newton": mujoco.mjtSolver.mjSOL_NEWTON, "cg": mujoco.mjtSolver.mjSOL_CG}
        if cfg.solver not in solvers:
            raise ValueError(f"EnvConfig.solver: {cfg.solver!r} is not one of {', '.join(solvers)}")
        m.opt.solver = int(solvers[cfg.solver])
    if cfg.solver_iterations:
        m.opt.iterations = cfg.solver_iterations
    if cfg.ls_iterations:
        m.opt.ls_iterations = cfg.ls_iterations
    if cfg.timestep:
        m.opt.timestep = cfg.timestep
    if not cfg.eulerdamp:
        m.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
    if cfg.friction_cone:
        cones = {"pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL, "elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC}
        if cfg.friction_cone not in cones:
            raise ValueError(f"EnvConfig.friction_cone: {cfg.friction_cone!r} is not one of {', '.join(cones)}")
        m.opt.cone = int(cones[cfg.friction_cone])
        if cfg.friction_cone == "elliptic":  # MJX has no condim-1 contacts under an elliptic cone
            m.geom_condim[m.geom_condim == 1] = 3
            m.pair_dim[m.pair_dim == 1] = 3
    return m


def _quat_mul(a: jax.Array, b: jax.Array) -> jax.Array:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return jnp.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


class PedestrianEnv:
    def __init__(self, library: MotionLibrary, config: EnvConfig = EnvConfig(), mj_model=None, path_pool=None):
        self.cfg = config
        self.mj_model = physics_model(config, mj_model)
        self.model = mjx.put_model(self.mj_model)
        self.substeps = int(round(1.0 / (config.control_hz * self.mj_model.opt.timestep)))
        if self.substeps < 1 or abs(self.substeps * self.mj_model.opt.timestep * config.control_hz - 1) > 1e-3:
            raise ValueError(f"timestep {self.mj_model.opt.timestep} does not divide the control period")
        self.dt = 1.0 / config.control_hz
        lo, hi = self.mj_model.actuator_ctrlrange.T
        try:
            off, half = H.pd_action_map(config.pd_offset, lo, hi)
        except ValueError as e:
            raise ValueError(f"EnvConfig.pd_offset: {e}") from None
        self._act_mid, self._act_half = jnp.asarray(off), jnp.asarray(half)
        self.action_size = int(self.mj_model.nu)
        self.path_len = path_len_of(config)
        # planner paths in the local frame (origin, heading +x), (P, path_len, 2); None: random paths only
        self.path_pool = None
        if path_pool is not None:
            pool = np.asarray(path_pool, np.float32)
            if pool.ndim != 3 or pool.shape[1:] != (self.path_len, 2) or not np.isfinite(pool).all():
                raise ValueError(f"path_pool must be finite (P, {self.path_len}, 2), got {pool.shape}")
            self.path_pool = jnp.asarray(pool)
        self._ref_qpos = jnp.asarray(library.qpos)
        self._ref_qvel = jnp.asarray(library.qvel)
        self._ref_frames = library.num_frames
        self._ref_speed = jnp.linalg.norm(self._ref_qvel[:, :2], axis=-1)  # root speed of each frame
        if config.path_start_speed not in ("random", "frame", "mixed"):
            raise ValueError(f"path_start_speed {config.path_start_speed!r}: expected 'random', 'frame' or 'mixed'")
        try:
            init_p = sampling_weights(library.clip_id, config.init_sampling)
        except ValueError as e:
            raise ValueError(f"init_sampling: {e}") from None
        if config.init_max_speed > 0:
            slow = np.asarray(self._ref_speed) <= config.init_max_speed
            if not slow.any():
                raise ValueError(f"init_max_speed {config.init_max_speed} m/s: no library frame is that slow")
            init_p = np.where(slow, init_p, 0.0)
            init_p = init_p / init_p.sum()
        self._init_p = jnp.asarray(init_p, jnp.float32)
        self.library = library
        self._data0 = mjx.make_data(self.model)
        self.obs_size = Fe.PROPRIO_SIZE + 2 * config.traj_points + config.task_slots + config.task_kinds

        m = self.mj_model
        self._geom_type = jnp.asarray(m.geom_type[1:])  # geom 0 is the floor
        self._geom_size = jnp.asarray(m.geom_size[1:], jnp.float32)
        assert m.geom_bodyid[0] == 0, "the floor must be geom 0"
        lim = np.concatenate([np.full(3, config.max_root_lin_vel), np.full(3, config.max_root_ang_vel),
                              np.full(m.nv - 6, config.max_joint_vel)]).astype(np.float32)
        self._qvel_limit = jnp.asarray(np.where(lim > 0, lim, np.inf))

    # -- pieces ---------------------------------------------------------------------------------
    def _physics_step(self, d: mjx.Data) -> tuple[mjx.Data, jax.Array]:
        """One physics step with qvel clipped to the limits; also whether the clip acted."""
        d = mjx.step(self.model, d)
        v = d.qvel
        v = v.at[2].set(jnp.minimum(v[2], self.cfg.max_root_up_vel))
        v = jnp.clip(v, -self._qvel_limit, self._qvel_limit)
        return d.replace(qvel=v), jnp.any(jnp.abs(v - d.qvel) > 1e-6)

    def _lowest_geom_z(self, d: mjx.Data) -> jax.Array:
        """Lowest point of any body geom (sphere, capsule, box) above the floor plane."""
        z = d.geom_xpos[1:, 2]
        rz = jnp.abs(d.geom_xmat[1:, 2, :])  # |z component| of each geom's local axes
        sz = self._geom_size
        sphere = z - sz[:, 0]
        capsule = z - sz[:, 0] - rz[:, 2] * sz[:, 1]
        box = z - jnp.sum(rz * sz, axis=-1)
        low = jnp.where(self._geom_type == int(mujoco.mjtGeom.mjGEOM_SPHERE), sphere,
                        jnp.where(self._geom_type == int(mujoco.mjtGeom.mjGEOM_CAPSULE), capsule, box))
        return jnp.min(low)

    def _observe(self, d: mjx.Data, path: jax.Array, t: jax.Array, task: jax.Array, task_mask: jax.Array):
        lin, ang = body_velocities(d)
        xpos, xquat = d.xpos[1:], d.xquat[1:]
        prop = Fe.proprioception(xpos, xquat, lin, ang)
        idx = t + self.cfg.traj_stride * (1 + jnp.arange(self.cfg.traj_points))
        pts = path[jnp.clip(idx, 0, self.path_len - 1)] - xpos[0, :2]
        pts = Fe.to_heading_2d(pts, Fe.heading(xquat[0])).reshape(-1)
        return jnp.concatenate([prop, pts, task, task_mask])

    def _amp_feat(self, d: mjx.Data) -> jax.Array:
        return Fe.amp_features(d.qpos, d.qvel, d.xpos[1:])

    def _fallen(self, d: mjx.Data) -> jax.Array:
        return (d.xpos[3, 2] < self.cfg.fall_head_height) | (d.xpos[1, 2] < self.cfg.fall_pelvis_height)

    def _init_pose(self, key: jax.Array, path_speed: jax.Array | None = None
                   ) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        """qpos, qvel, is_fallen_start, library frame: a reference frame, perturbed, or dropped in a fallen pose.
        With a given path's start speed and start_frame_match on, the frame is one of that speed."""
        k_frame, k_mode, k_rot, k_vel, k_joint = jax.random.split(key, 5)
        # (the executor's native starts repeat these draws)
        if path_speed is not None and self.cfg.start_frame_match > 0:
            i = start_frame_index(k_frame, self._ref_speed, path_speed, self.cfg.start_frame_match)
        elif self.cfg.init_sampling == "frame" and self.cfg.init_max_speed <= 0:
            i = jax.random.randint(k_frame, (), 0, self._ref_frames)  # uniform (as _init_p): the draws of old runs
        else:
            i = jax.random.choice(k_frame, self._ref_frames, p=self._init_p)
        qpos, qvel = self._ref_qpos[i], self._ref_qvel[i]
        # move the root to the origin keeping its height
        qpos = qpos.at[:2].set(0.0)
        u = jax.random.uniform(k_mode)
        fallen = u < self.cfg.fallen_init_prob
        perturb = (u >= self.cfg.fallen_init_prob) & (u < self.cfg.fallen_init_prob + self.cfg.perturb_init_prob)
        # fallen: random orientation with the pelvis low, random joints within limits, at rest
        rq = jax.random.normal(k_rot, (4,))
        rq = rq / jnp.linalg.norm(rq)
        lo, hi = self.mj_model.jnt_range[1:, 0], self.mj_model.jnt_range[1:, 1]
        jr = jax.random.uniform(k_joint, (H.NUM_JOINTS,), minval=lo, maxval=hi)
        joints_fallen = 0.5 * qpos[7:] + 0.5 * jr
        qpos_fallen = jnp.concatenate([jnp.array([0.0, 0.0, 1.0]), rq, joints_fallen])
        qpos = jnp.where(fallen, qpos_fallen, qpos)
        qvel = jnp.where(fallen, jnp.zeros_like(qvel), qvel)
        qvel = jnp.where(perturb, qvel + 0.5 * jax.random.normal(k_vel, qvel.shape), qvel)
        # fallen poses: drop from just above the floor; reference poses: only lift out of the floor
        d = mjx.kinematics(self.model, self._data0.replace(qpos=qpos))
        lowest = self._lowest_geom_z(d)
        lift = jnp.where(fallen, self.cfg.fallen_clearance - lowest, jnp.maximum(0.0, -lowest))
        return qpos.at[2].add(lift), qvel, fallen, i.astype(jnp.int32)

    def start_data(self, qpos: jax.Array, qvel: jax.Array) -> mjx.Data:
        """Physics data of a start pose, PD targets at its hinge angles."""
        d = mjx.forward(self.model, self._data0.replace(qpos=qpos, qvel=qvel, ctrl=qpos[7:]))
        # make_data has weakly typed scalars (time); step outputs strong ones: unify them, or every
        # jitted function fed first by reset and then by step would compile twice
        return jax.tree_util.tree_map(lambda x: x.astype(x.dtype) if isinstance(x, jax.Array) else x, d)

    # -- API ---------------------------------------------------------------------------------------
    def reset(self, key: jax.Array, path: jax.Array | None = None) -> State:
        k_pose, k_path, k_next = jax.random.split(key, 3)
        speed = None if path is None else start_speed(path, self.cfg.control_hz)
        qpos, qvel, fallen, frame = self._init_pose(k_pose, speed)
        yaw = Fe.heading(qpos[3:7])
        if path is not None:
            # executor: start on the given path, facing along its first segment
            ahead = path[jnp.minimum(self.cfg.traj_stride, path.shape[0] - 1)] - path[0]
            want = jnp.where(jnp.linalg.norm(ahead) > 1e-3, jnp.arctan2(ahead[1], ahead[0]), yaw)
            dq = jnp.array([jnp.cos((want - yaw) / 2), 0.0, 0.0, jnp.sin((want - yaw) / 2)])
            qpos = qpos.at[3:7].set(_quat_mul(dq, qpos[3:7])).at[:2].set(path[0])
            c, s = jnp.cos(want - yaw), jnp.sin(want - yaw)
            rz = jnp.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            qvel = qvel.at[:3].set(rz @ qvel[:3])  # angular part is in the pelvis frame: unchanged
            qvel = start_velocity_scale(path, qvel, self.cfg) * qvel
            yaw = want
        else:
            v0 = None  # "random": the first segment's target
            if self.cfg.path_start_speed != "random":
                v0 = jnp.linalg.norm(qvel[:2])  # the start frame's speed (fallen: 0)
            if self.cfg.path_start_speed == "mixed":  # its own key: the other draws stay those of "frame"/"random"
                v0 = jnp.where(jax.random.uniform(jax.random.fold_in(k_path, 2)) < 0.5, v0, jnp.nan)
            local, _ = random_path(k_path, self.cfg, self.path_len, self.dt, v0, self.cfg.hold_start_speed)
            if self.path_pool is not None and self.cfg.plan_path_prob > 0:
                k_use, k_pick = jax.random.split(jax.random.fold_in(k_path, 1))
                planned = self.path_pool[jax.random.randint(k_pick, (), 0, self.path_pool.shape[0])]
                local = jnp.where(jax.random.uniform(k_use) < self.cfg.plan_path_prob, planned, local)
            c, s = jnp.cos(yaw), jnp.sin(yaw)
            path = local @ jnp.array([[c, s], [-s, c]]) + qpos[:2]
        d = self.start_data(qpos, qvel)
        t = jnp.zeros((), jnp.int32)
        task = jnp.zeros(self.cfg.task_slots)
        task_mask = jnp.zeros(self.cfg.task_kinds)
        info = {"t": t, "path": path, "fallen_start": fallen, "key": k_next, "task": task, "task_mask": task_mask,
                "amp_feat": self._amp_feat(d), "truncation": jnp.zeros(()),
                "ref_frame": frame}  # the library frame the start came from (the trainer's AMP history)
        if self.cfg.max_lead > 0:
            info["t_ref"] = t  # the observed path's clock (see EnvConfig.max_lead)
        metrics = {"task_reward": jnp.zeros(()), "deviation": jnp.zeros(()), "fell": jnp.zeros(()),
                   "blown_up": jnp.zeros(()), "qvel_clipped": jnp.zeros(())}
        return State(d, self._observe(d, path, t, task, task_mask), jnp.zeros(()), jnp.zeros(()), metrics, info)

    def advance(self, d0: mjx.Data, action: jax.Array) -> tuple[mjx.Data, jax.Array, jax.Array]:
        """One control step of physics from d0 under a policy action: (data, qvel clipped, blown up). A blown-up
        simulation must not poison the batch (rewards, statistics, gradients): it returns d0 unchanged."""
        cfg = self.cfg
        target = self._act_mid + self._act_half * cfg.action_scale * jnp.clip(action, -1.0, 1.0)

        def sub(_, carry):
            x, clipped = carry
            x, c = self._physics_step(x)
            return x, clipped | c

        d, clipped = jax.lax.fori_loop(0, self.substeps, sub, (d0.replace(ctrl=target), jnp.zeros((), bool)))
        bad = (~jnp.all(jnp.isfinite(d.qpos)) | ~jnp.all(jnp.isfinite(d.qvel))
               | (jnp.max(jnp.abs(d.qvel)) > cfg.blowup_qvel))
        return select_data(bad, d0, d), clipped, bad

    def step(self, state: State, action: jax.Array) -> State:
        cfg = self.cfg
        d, clipped, bad = self.advance(state.pipeline_state, action)  # a blow-up ends the episode below
        t = state.info["t"] + 1
        path = state.info["path"]
        p_ref = path[jnp.clip(t, 0, self.path_len - 1)]
        dev = jnp.linalg.norm(d.xpos[1, :2] - p_ref)
        task_reward = jnp.exp(-2.0 * dev)
        fell = self._fallen(d) & (~state.info["fallen_start"] | (t > cfg.recover_grace_steps))
        too_far = (dev > cfg.max_deviation) & (~state.info["fallen_start"] | (t > cfg.recover_grace_steps))
        trunc = t >= cfg.episode_steps
        done = fell | too_far | bad | trunc
        info = dict(state.info, t=t, amp_feat=self._amp_feat(d),
                    truncation=(trunc & ~(fell | too_far | bad)).astype(jnp.float32))
        t_obs = t
        if cfg.max_lead > 0:
            t_obs = advance_reference_clock(state.info["t_ref"], path, d.xpos[1, :2], cfg.max_lead)
            info["t_ref"] = t_obs
        obs = self._observe(d, path, t_obs, info["task"], info["task_mask"])
        metrics = {"task_reward": task_reward, "deviation": dev, "fell": fell.astype(jnp.float32),
                   "blown_up": bad.astype(jnp.float32), "qvel_clipped": clipped.astype(jnp.float32)}
        return State(d, obs, task_reward, done.astype(jnp.float32), metrics, info)


def make_env(config: EnvConfig = EnvConfig(), library: MotionLibrary | None = None, path_pool=None) -> PedestrianEnv:
    if library is None:
        from chatdyn.pedestrian.motion.library import load_default_library

        library = load_default_library(time_scales=config.clip_time_scales)
    return PedestrianEnv(library, config, path_pool=path_pool)


__all__ = ["EnvConfig", "env_config_from_dict", "State", "PedestrianEnv", "make_env", "PHYSICS_FIELDS", "physics_model",
           "random_path", "path_len_of", "body_velocities", "advance_reference_clock", "start_speed", "start_frame_index",
           "select_data", "select_state", "where_batch"]

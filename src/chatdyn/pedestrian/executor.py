"""Pedestrian executor: every pedestrian of many plans walked by the policy in ONE batched MJX rollout.

    plans = track_pedestrians(plans)                     # the shipped policy (weights/policy.msgpack: hierarchical)
    plans = track_pedestrians(plans, weights=WEIGHTS.with_name("direct_pd.msgpack"))  # its direct-PD teacher
    plans = track_pedestrians(plans, weights="w.msgpack")  # a weight file or a training checkpoint
    plans = track_pedestrians(plans, params=policy)       # explicit parameters (tests, evaluation)

Planned paths are resampled to the 30 Hz control rate and padded to a few fixed shapes (frames to
a multiple of 64, pedestrians to a power of two >= 4, then to a multiple of the device count) so
compiled rollouts are reused across calls; the batch is split over the visible devices. Past its
last point a path goes on at its end velocity (extend_path): the policy looks 2 s ahead, and a
path held at its end would show every pedestrian still walking at the end of a plan a stop. Before its
first point a path gets a simulated run-up (lead_in, cut from the result), so frame 0 is a pedestrian
already moving at the path's start speed, not a clip pose put down there.
Each pedestrian gains `frames` = {"t", "x", "y", "heading", "speed"} of its pelvis at 30 Hz and, in
`extra`, "bodies" (15 names), "body_pos" (frames x 15 x 3, metres, z up), "body_rot" (frames x 15 x 4,
wxyz, world), "joints" and "joint_angles" (frames x 28, radians). Vehicles are left untouched.
"""

from __future__ import annotations

import copy
import dataclasses
import time
from dataclasses import dataclass
from functools import lru_cache, partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from chatdyn import parallel as par
from chatdyn.errors import ChatDynError, PlanError
from chatdyn.pedestrian import features as Fe
from chatdyn.pedestrian import humanoid as H
from chatdyn.pedestrian.env import REST_FRAMES, REST_SPEED, EnvConfig, PedestrianEnv, env_config_from_dict, start_speed
from chatdyn.rl import checkpoint, normalize
from chatdyn.rl.networks import make_mlp
from chatdyn.schema import ScenePlan

WEIGHTS = Path(__file__).parent / "weights" / "policy.msgpack"
FPS = 30.0
FRAME_MULTIPLE = 64
MIN_BATCH = 4
INIT_CLIPS = ("motions/isaaclab_amp/humanoid_walk.npz",)  # reference starts: a walking pose
# The start clips are also played at these speeds (motion.format.time_scaled): the walk at 0.8x gives start frames
# at 0.82-1.47 m/s beside the recorded 1.35-1.84, which START_FRAME_MATCH picks by the path's start speed. Not
# 1.25x (up to 2.3 m/s) nor the run: policies fall about a second after a start that fast (session 26, export 1993,
# 1024 held-out paths: 23 and 29 of the 126 starts at >= 2.5 m/s fell, against 3 from walking frames; session 27,
# the shipped 2441 with the run and the run at 0.8x added: 29 of 126 and 38 of 143 on two sets, against 1 and 7).
INIT_TIME_SCALES = (0.8,)
# m: the observed path waits while the humanoid is further than this behind it (EnvConfig.max_lead);
# inside the 3 m at which the shipped policy's training episodes ended
MAX_LEAD = 2.0
# A pedestrian whose path starts at rest starts from its (walking) start frame with this share of the
# frame's velocities (EnvConfig.rest_start_vel_scale). Policy 3044, C MuJoCo, 256 paths each: standing
# for 10 s, lurch 0.45 -> 0.08 m and falls 8 -> 0; standing 1-4 s then walking, E_f 0.34 -> 0.13 m and
# falls 17 -> 7; on the held-out random paths (512) E_f 0.165 -> 0.154 m, falls 8 -> 9. 0.15 and 0 fell
# more, 0.6 lurched more.
REST_START_VEL_SCALE = 0.3
# Any other path starts with its frame's velocities scaled by the path's start speed over the frame's, clipped
# to this range (EnvConfig.start_vel_scale_min/max): the start frames walk at 0.82-1.84 m/s, so a fast path
# began too slow and lagged for its first seconds. Shipped export, C MuJoCo, held-out 10 s paths, E_f without
# falls: 0.141 -> 0.124 m (1024 paths, seed 0), 0.133 -> 0.119 (768, seed 7); falls 14 -> 13 and 12 -> 14. A
# higher cap fell more (1.2: 1.7 %, 1.3: 2.0 % on the 1024); slowing slow starts did nothing (session 18). The
# floor is 0.9 since the start frames are matched to the path's speed (START_FRAME_MATCH, session 26).
START_VEL_SCALE = (0.9, 1.15)
# m/s (EnvConfig.start_frame_match; 0 = off): draw the start frame among the start clips' frames within this of the
# path's start speed (the nearest ones if none is), instead of any. With INIT_TIME_SCALES, the export 1993 on
# the 1024 held-out 10 s paths (C MuJoCo; pedestrian_runs.md, session 26): seed 0 E_f 0.127 -> 0.099 m, falls
# 1.9 -> 1.6 %, FID 269 -> 262; seed 1 0.133 -> 0.115 m, falls 2.1 -> 2.4 %, FID 286 -> 310 (40 and 41 falls in
# the 2048). Policies fall about a second after a running start drawn so (the run clip among INIT_CLIPS:
# sessions 23, 24, 26, 27), which is why the start clips stay a walk.
START_FRAME_MATCH = 0.3
# A pedestrian that fell is simulated again from this many fresh start draws (another start frame among
# START_FRAME_MATCH's, its own key per try; retry_falls), and the first try that stays upright replaces the fall.
# Every kept result is one whole physics rollout from frame 0: nothing is spliced. The shipped 2441 on the
# held-out 10 s paths with 2 retries (C MuJoCo, the eval's executor table, pedestrian_runs.md, session 28): falls
# 12 -> 4 of 1024 (E_f 0.089 -> 0.079 m), 18 -> 4 (0.110 -> 0.082), 61 -> 13 of 4096 (0.107 -> 0.079); in a probe a
# third retry kept 0, 1 and 6 more.
RETRIES = 2
# An MJX retry batch up to this size is padded to the first rollout's batch, so it reuses that compiled shape (a GPU
# rollout this small costs its steps' latency, not its width); a larger first batch gets a retry batch of its own
# power of two, one more compile rather than twice the work.
RETRY_SHARED_BATCH = 1024
# A run-up simulated before every path's first point and cut from the result (lead_in): the humanoid starts from a
# walking frame (<= 1.84 m/s; faster start frames fall, above) this many frames before the path begins, on a straight
# line into its start, and reaches the path's start speed LEAD_IN_SETTLE_S before it, so frame 0 is a pedestrian
# already moving as its path asks rather than a clip pose put down there. 64 frames are one FRAME_MULTIPLE: a 10 s
# path simulates 384 frames instead of 320. A fall in the run-up is the pedestrian's fall (frame 0's flag).
LEAD_IN_FRAMES = 64
LEAD_IN_FROM = 1.8  # m/s: the run-up's first speed at most (the start frames' top speed)
LEAD_IN_ACCEL = 1.5  # m/s^2, from LEAD_IN_FROM up to a faster path's start speed (3 m/s in 0.8 s)
LEAD_IN_SETTLE_S = 0.7  # s at the path's start speed before its first point
# control steps over which a path's end velocity is measured (0.2 s) for its continuation (extend_path)
END_VELOCITY_FRAMES = 6


@dataclass(frozen=True)
class Policy:
    params: Any  # {"mlp": flax params, "log_std": (28,)}
    obs_stats: normalize.RunningStats
    env_config: EnvConfig = EnvConfig()
    meta: dict = dataclasses.field(default_factory=dict, compare=False)
    # the frozen low level of a hierarchical policy: a latent.LowLevel (hierarchy "high", over ASE skills) or a
    # pulse.Student (hierarchy "pulse", over a PULSE prior + decoder); None for direct PD control
    low: Any = None
    activation: str = "relu"  # the MLP's (a PULSE student's encoder, run as a policy, has SiLU)

    @property
    def hidden(self) -> tuple[int, ...]:
        return hidden_sizes(self.params["mlp"])

    @property
    def low_key(self) -> tuple | None:
        """The low level's static shape (latent.low_composer), or None for direct PD control."""
        return None if self.low is None else self.low.key

    def tree(self) -> dict:
        """The parameters a compiled rollout takes: the MLP, and the frozen low level when there is one."""
        if self.low is None:
            return self.params
        return dict(self.params, low=self.low.low_tree())


def make_actor(hidden: tuple[int, ...], action_size: int, low_key: tuple | None, activation: str = "relu"):
    """act(tree, stats, obs) -> PD actions: the policy mean, or the low level's action for its latent."""
    from chatdyn.pedestrian.latent import low_composer

    compose, latent_dim = (None, None) if low_key is None else low_composer(low_key)
    net = make_mlp(hidden, action_size if low_key is None else latent_dim, act=activation, out_scale=0.01)

    def act(tree, stats, obs):
        a = net.apply(tree["mlp"], normalize.normalize(stats, obs))
        return a if compose is None else compose(tree["low"], obs, a)

    return act


def mlp_io(mlp_params) -> tuple[int, int]:
    """(input, output) widths of a flax MLP's params."""
    layers = mlp_params["params"]
    names = sorted(layers, key=lambda n: int(n.split("_")[-1]))
    return int(layers[names[0]]["kernel"].shape[0]), int(layers[names[-1]]["kernel"].shape[1])


def hidden_sizes(mlp_params) -> tuple[int, ...]:
    """Hidden widths of a flax MLP's params (every Dense layer but the head)."""
    layers = mlp_params["params"]
    names = sorted(layers, key=lambda n: int(n.split("_")[-1]))
    return tuple(int(layers[n]["kernel"].shape[1]) for n in names[:-1])


def _env_config_from(cfg: dict) -> EnvConfig:
    return env_config_from_dict(cfg.get("env", cfg) if isinstance(cfg, dict) else {})


def load_policy(path: str | Path) -> Policy:
    """A weight file written by train_pedestrian.py --export, or a full training checkpoint."""
    path = Path(path)
    header = checkpoint.read_header(path, "pedestrian policy file")
    from chatdyn.pedestrian import latent, pulse

    if header["checkpoint"]:  # a training checkpoint: rebuild the trainer's state layout from its config
        from chatdyn.pedestrian import ppo

        learner, step, cfg, _ = ppo.restore_checkpoint_file(path)
        _refuse_skill(path, cfg)
        hierarchy = cfg.get("hierarchy")
        low = (latent.load_low_level(cfg["low_level"]) if hierarchy == "high" else
               pulse.load_student(cfg["low_level"]) if hierarchy == "pulse" else None)
        return Policy(learner.export_policy, learner.obs_stats, _env_config_from(cfg),
                      {"config": cfg, "iteration": step},
                      low, cfg.get("policy_activation", "relu"))
    raw, meta = checkpoint.load_params(path)
    if meta.get("format") == pulse.FORMAT:  # a path follower's distilled student: its encoder is the high level
        student = pulse.student_from(raw, meta, str(path))  # its errors name the file
        try:
            return pulse.as_policy(student)
        except ChatDynError as e:
            raise ChatDynError(f"{path}: {e}") from None
    if "policy" not in raw or "obs_stats" not in raw:
        raise ChatDynError(f"{path}: expected 'policy' and 'obs_stats' in the weight file")
    cfg = meta.get("config", {}) or {}
    _refuse_skill(path, cfg)
    params = jax.tree_util.tree_map(jnp.asarray, raw["policy"])
    low, hierarchy = None, cfg.get("hierarchy")
    if hierarchy in latent.LOW_LEVEL_HIERARCHIES:
        if "low" not in raw:
            raise ChatDynError(f"{path}: a high-level policy without its low level ('low' is missing)")
        where = f"{path} (its low level)"
        low = (latent.low_level_from(raw["low"], cfg.get("latent_dim"), where) if hierarchy == "high" else
               pulse.student_from(raw["low"], meta.get("low_level") or {}, where))
    return Policy(params, normalize.from_stored(raw["obs_stats"]), _env_config_from(cfg), meta, low,
                  cfg.get("policy_activation", "relu"))


def _refuse_skill(path, cfg: dict) -> None:
    if isinstance(cfg, dict) and cfg.get("hierarchy") == "skill":
        raise ChatDynError(f"{path}: a low-level skill controller (it needs a latent, not a path); train a "
                           "--hierarchy high policy on it and run that")
    if isinstance(cfg, dict) and cfg.get("task", "follow") != "follow":
        raise ChatDynError(f"{path}: a motion imitator (task {cfg.get('task')!r}: it tracks reference clips, "
                           "not paths); eval/pedestrian_imitation_eval.py evaluates it")


def as_policy(params, env_config: EnvConfig | None = None) -> Policy:
    """A Policy from a Policy, or from {"policy": {"mlp", "log_std"}, "obs_stats"} (e.g. a fresh init)."""
    if isinstance(params, Policy):
        return params if env_config is None else dataclasses.replace(params, env_config=env_config)
    if not isinstance(params, dict) or "policy" not in params or "obs_stats" not in params:
        raise ChatDynError("pedestrian params: expected a Policy or a dict with 'policy' and 'obs_stats'")
    return Policy(params["policy"], normalize.from_stored(params["obs_stats"]), env_config or EnvConfig())


def _find_policy(params, weights) -> Policy:
    if params is not None:
        return as_policy(params)
    if weights is not None:
        return load_policy(weights)
    if not WEIGHTS.exists():
        raise ChatDynError(f"no trained pedestrian policy is shipped ({WEIGHTS} is missing): train one with "
                           "train/train_pedestrian.py and pass weights=..., or pass params explicitly")
    return load_policy(WEIGHTS)


def rollout_env_config(env_config: EnvConfig, n_frames: int, max_lead: float | None = None) -> EnvConfig:
    """The training env without training-time start noise and terminations (and with frame-uniform
    starts from the executor's start clips, whatever training drew), for n_frames frames; the
    observed path waits for a humanoid that falls more than `max_lead` behind (default MAX_LEAD; 0: off)."""
    return dataclasses.replace(env_config, episode_steps=n_frames, fallen_init_prob=0.0, perturb_init_prob=0.0,
                               max_deviation=1e9, max_lead=MAX_LEAD if max_lead is None else max_lead,
                               init_sampling="frame", rest_start_vel_scale=REST_START_VEL_SCALE,
                               start_vel_scale_min=START_VEL_SCALE[0], start_vel_scale_max=START_VEL_SCALE[1],
                               start_frame_match=START_FRAME_MATCH)


def start_library():
    """The executor's start frames: INIT_CLIPS (with mirrors) at their recorded speed and at INIT_TIME_SCALES."""
    from chatdyn.pedestrian.motion.library import load_default_library

    return load_default_library(clips=INIT_CLIPS, time_scales=INIT_TIME_SCALES)


@lru_cache(maxsize=8)
def _env(env_config: EnvConfig, n_frames: int) -> PedestrianEnv:
    return PedestrianEnv(start_library(), rollout_env_config(env_config, n_frames))


@lru_cache(maxsize=8)
def _rollout_fn(env_config: EnvConfig, hidden: tuple[int, ...], n_frames: int, devices: tuple = (),
                low_key: tuple | None = None, activation: str = "relu"):
    env = _env(env_config, n_frames)
    act = make_actor(hidden, env.action_size, low_key, activation)
    mesh = par.make_mesh(list(devices) or par.devices(1))
    rep, rows = par.sharding(mesh, par.P()), par.sharding(mesh, par.P(par.DATA))

    # The batch (paths, keys) arrives split over the devices and XLA partitions the rollout along
    # it (envs never interact); shard_map around the MJX step crashes XLA's CPU compiler.
    @partial(jax.jit, in_shardings=(rep, rep, rows, rows), out_shardings=rows)
    def run(params, stats, paths, keys):
        s0 = jax.vmap(env.reset)(keys, paths)

        def record(s):
            d = s.pipeline_state
            return {"qpos": d.qpos, "qvel": d.qvel, "xpos": d.xpos[:, 1:], "xquat": d.xquat[:, 1:],
                    "fell": s.metrics["fell"] > 0}

        def one(s, _):
            s = jax.vmap(env.step)(s, act(params, stats, s.obs))
            return s, record(s)

        _, rec = jax.lax.scan(one, s0, None, length=n_frames - 1)
        first = record(s0)
        first["fell"] = jnp.zeros_like(first["fell"])
        out = jax.tree_util.tree_map(lambda f, r: jnp.concatenate([f[None], r]).swapaxes(0, 1), first, rec)
        return jax.lax.with_sharding_constraint(out, rows)

    return env, run


def _check_policy(policy: Policy, env) -> None:
    """The policy's input/output widths against an env's (PedestrianEnv or native.NativeEnv)."""
    n_in, n_out = mlp_io(policy.params["mlp"])
    want_out = env.action_size if policy.low is None else policy.low.latent_dim
    if n_in != env.obs_size or n_out != want_out:
        raise ChatDynError(f"pedestrian policy maps {n_in} -> {n_out}, the env needs {env.obs_size} -> "
                           f"{want_out} (trained with another EnvConfig?)")
    if policy.low is not None and policy.low.action_size != env.action_size:
        raise ChatDynError(f"pedestrian low level acts on {policy.low.action_size} joints, "
                           f"the env has {env.action_size}")


BACKENDS = ("auto", "mjx", "native")


def backend_for(backend: str, devices: tuple) -> str:
    """'auto': C MuJoCo (pedestrian/native.py) when the rollout would run on CPUs — MJX's XLA compile
    costs ~1 min there and its warm steps are ~6x slower — else the batched MJX rollout."""
    if backend not in BACKENDS:
        raise ChatDynError(f"pedestrian backend {backend!r}: expected one of {', '.join(BACKENDS)}")
    if backend == "auto":
        return "native" if all(d.platform == "cpu" for d in devices) else "mjx"
    return backend


def extend_path(path: np.ndarray, length: int) -> np.ndarray:
    """`path` (L, 2) at 30 Hz continued to `length` points at its end velocity (the mean over its last
    END_VELOCITY_FRAMES steps): a path that ends at rest is held at its last point, one that ends
    walking walks on, straight, at that speed."""
    extra = length - path.shape[0]
    if extra <= 0:
        return path
    k = min(END_VELOCITY_FRAMES, path.shape[0] - 1)
    velocity = (path[-1] - path[-1 - k]) / k
    tail = path[-1] + velocity * np.arange(1, extra + 1, dtype=path.dtype)[:, None]
    return np.concatenate([path, tail])


def lead_in(path: np.ndarray, frames: int) -> np.ndarray:
    """The (frames, 2) run-up before `path` (L, 2) at 30 Hz (see LEAD_IN_FRAMES): held at its first point where the
    path starts at rest (env.REST_SPEED over env.REST_FRAMES), else a straight line into that point along the path's
    start direction, at min(start speed, LEAD_IN_FROM) at first, accelerating at LEAD_IN_ACCEL to the start speed
    reached LEAD_IN_SETTLE_S before the path begins."""
    path = np.asarray(path)
    speed = float(start_speed(path, FPS, np))
    if speed < REST_SPEED:
        return np.repeat(path[:1], frames, axis=0)
    k = min(REST_FRAMES, len(path) - 1)
    direction = (path[k] - path[0]) / np.linalg.norm(path[k] - path[0])
    before = (np.arange(1, frames + 1) - 0.5) / FPS  # mid-times of the run-up's steps, seconds before the start
    steps = np.clip(speed - LEAD_IN_ACCEL * (before - LEAD_IN_SETTLE_S), min(speed, LEAD_IN_FROM), speed) / FPS
    return (path[0] - np.cumsum(steps)[::-1, None] * direction).astype(path.dtype)


def _batch_for(n_paths: int, n_devices: int, min_batch: int = MIN_BATCH) -> int:
    return par.padded_size(max(min_batch, 1 << (n_paths - 1).bit_length()), n_devices)


def rollout(policy: Policy, paths: list[np.ndarray], key: jax.Array, devices: int | None = None,
            backend: str = "auto", n_frames: int | None = None, min_batch: int = MIN_BATCH,
            lead: int = LEAD_IN_FRAMES) -> dict:
    """Roll the policy out along xy paths sampled at 30 Hz (each (L_i, 2)).

    `key` is one PRNG key, split into one per path, or (N, 2) keys, one per path. Returns arrays of shape
    (N, n_frames, ...) with n_frames the padded length (or the given one, at least it): qpos, qvel, xpos
    (15 bodies), xquat (wxyz) and fell; frame 0 is the start state. backend: see `backend_for`; the MJX
    batch is padded to a power of two >= min_batch (a larger min_batch reuses a compiled batch shape). Each path is
    simulated after a run-up of `lead` frames (lead_in; 0: none), cut from the result; frame 0 then is the state at
    the path's first point, and its `fell` says whether the pedestrian fell in the run-up."""
    paths = [np.asarray(p, np.float32) for p in paths]
    for i, p in enumerate(paths):
        if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 2 or not np.isfinite(p).all():
            raise PlanError(f"pedestrian path {i}: expected finite (L >= 2, 2) xy points at 30 Hz, got {p.shape}")
    need = int(np.ceil(max(p.shape[0] for p in paths) / FRAME_MULTIPLE) * FRAME_MULTIPLE)
    if n_frames is not None and (n_frames < need or n_frames % FRAME_MULTIPLE):
        raise ChatDynError(f"pedestrian rollout: n_frames {n_frames} must be a multiple of {FRAME_MULTIPLE} >= {need}")
    n_frames = n_frames or need
    if lead < 0:
        raise ChatDynError(f"pedestrian rollout: lead-in must be >= 0 frames, got {lead}")
    if lead:
        rec = rollout(policy, [np.concatenate([lead_in(p, lead), p]) for p in paths], key, devices, backend,
                      int(np.ceil((n_frames + lead) / FRAME_MULTIPLE) * FRAME_MULTIPLE), min_batch, lead=0)
        out = {k: np.array(v[:, lead:lead + n_frames]) for k, v in rec.items()}
        out["fell"][:, 0] = rec["fell"][:, :lead + 1].any(axis=1)
        return out
    keys = np.asarray(key)
    if keys.shape not in ((2,), (len(paths), 2)):
        raise ChatDynError(f"pedestrian rollout: key must be one PRNG key or {len(paths)} of them, got {keys.shape}")
    devs = tuple(par.devices(devices))
    if backend_for(backend, devs) == "native":
        from chatdyn.pedestrian.native import native_env, rollout_native  # lazy: native imports this module

        L = native_env(rollout_env_config(policy.env_config, n_frames)).path_len
        padded = np.stack([extend_path(p, L) for p in paths])
        return rollout_native(policy, padded, n_frames, keys)
    env, run = _rollout_fn(policy.env_config, policy.hidden, n_frames, devs, policy.low_key, policy.activation)
    _check_policy(policy, env)
    n = _batch_for(len(paths), len(devs), min_batch)
    padded = [extend_path(p, env.path_len) for p in paths]
    padded += [padded[0]] * (n - len(paths))
    if keys.ndim == 1:
        keys = np.asarray(jax.random.split(keys, n))
    else:  # pad rows are copies of the first path and key
        keys = np.concatenate([keys, np.repeat(keys[:1], n - len(paths), axis=0)])
    mesh = par.make_mesh(list(devs))
    out = run(*par.replicate((policy.tree(), policy.obs_stats), mesh), *par.shard((np.stack(padded), keys), mesh))
    return {k: np.asarray(v)[: len(paths)] for k, v in par.to_host(out).items()}


def retry_falls(policy: Policy, paths: list[np.ndarray], key: jax.Array, rec: dict, retries: int = RETRIES,
                devices: int | None = None, backend: str = "auto",
                lead: int = LEAD_IN_FRAMES) -> tuple[dict, np.ndarray]:
    """`rec` (rollout(policy, paths, key, ...)) with each fallen pedestrian's rows replaced by its first
    upright retry (see RETRIES), each with the rollout's run-up of `lead` frames; a path falls if it does within
    its own length. All tries of all fallen pedestrians run as one batch, on MJX in the first rollout's compiled
    shape while that is <= RETRY_SHARED_BATCH. Try t of path i draws with split(fold_in(key, t), N)[i], so the
    result does not depend on which other paths fell. Returns the new arrays and the kept try per path (0 = the
    first rollout; a path whose every try fell keeps try 0)."""
    if retries < 0:
        raise ChatDynError(f"pedestrian retries must be >= 0, got {retries}")
    lengths = [len(p) for p in paths]
    # a fall counts while the path lasts: frames past its end are padding that no caller keeps
    fell = np.array([np.asarray(rec["fell"][i, :n]).any() for i, n in enumerate(lengths)], bool)
    kept = np.zeros(len(paths), np.int32)
    idx = np.flatnonzero(fell)
    if retries == 0 or not len(idx):
        return rec, kept
    if np.asarray(key).shape != (2,):
        raise ChatDynError("pedestrian retries need the rollout's single PRNG key")
    tries = np.repeat(np.arange(1, retries + 1), len(idx))  # try-major: all first retries, then all second
    who = np.tile(idx, retries)
    keys = np.concatenate([np.asarray(jax.random.split(jax.random.fold_in(key, t), len(paths)))[idx]
                           for t in range(1, retries + 1)])
    first_batch = _batch_for(len(paths), len(tuple(par.devices(devices))))
    again = rollout(policy, [paths[i] for i in who], keys, devices, backend, n_frames=rec["fell"].shape[1],
                    min_batch=first_batch if first_batch <= RETRY_SHARED_BATCH else MIN_BATCH, lead=lead)
    upright = np.array([not np.asarray(again["fell"][j, :lengths[i]]).any() for j, i in enumerate(who)], bool)
    out = {k: np.array(v) for k, v in rec.items()}
    for j in range(len(who) - 1, -1, -1):  # backwards, so the earliest upright try is written last
        if upright[j]:
            for k in out:
                out[k][who[j]] = again[k][j]
            kept[who[j]] = tries[j]
    return out, kept


def resample_30hz(t: np.ndarray, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Times t0, t0 + 1/30, ... up to the last planned time, and the xy path linearly interpolated there."""
    n = int(np.floor((t[-1] - t[0]) * FPS + 1e-6)) + 1
    tt = t[0] + np.arange(n) / FPS
    return tt, np.stack([np.interp(tt, t, x), np.interp(tt, t, y)], axis=1)


def track_pedestrians(plans: list[ScenePlan], params=None, key: jax.Array | None = None,
                      weights: str | Path | None = None, devices: int | None = None,
                      backend: str = "auto", timings: dict | None = None, retries: int = RETRIES,
                      lead: int = LEAD_IN_FRAMES) -> list[ScenePlan]:
    """Execute every pedestrian of every plan in one batched rollout; returns new plans (inputs
    untouched). The batch is split over `devices` (a count; None = all visible). backend: 'auto'
    (C MuJoCo on CPU, MJX on accelerators), 'mjx' or 'native'. Frames and body arrays are numpy
    float64 arrays rounded to 0.1 mm (Python lists of ~80 k floats per pedestrian cost more than the
    GPU rollout for a thousand scenes); `timings` (a dict) gets "rollout" and "unpack" seconds. A pedestrian
    that fell is simulated again up to `retries` times (retry_falls); extra["executor"] gets "try" (the kept
    simulation, 0 = the first), "fell" (whether the kept one fell) and "lead_in_frames". Each pedestrian's frame
    0 comes after a run-up of `lead` frames into its first planned point (lead_in; 0: put down there from a
    walking clip pose)."""
    out = [copy.deepcopy(p) for p in plans]
    jobs = [(pi, a) for pi, p in enumerate(out) for a in p.actors if a.kind == "pedestrian"]
    if not jobs:
        return out
    policy = _find_policy(params, weights)
    key = jax.random.PRNGKey(0) if key is None else key
    times, paths = [], []
    for pi, a in jobs:
        tr = a.trajectory
        if len(tr) < 2:
            raise PlanError(f"plan {pi} pedestrian {a.id}: trajectory needs at least 2 frames, has {len(tr)}")
        if np.any(np.diff(tr.t) <= 0):
            raise PlanError(f"plan {pi} pedestrian {a.id}: trajectory times must increase")
        tt, xy = resample_30hz(tr.t, tr.x, tr.y)
        if len(tt) < 2:
            raise PlanError(f"plan {pi} pedestrian {a.id}: trajectory shorter than one 30 Hz frame")
        times.append(tt)
        paths.append(xy)
    devs = tuple(par.devices(devices))
    used = backend_for(backend, devs)
    t0 = time.perf_counter()
    rec = rollout(policy, paths, key, devices, used, lead=lead)
    rec, kept = retry_falls(policy, paths, key, rec, retries, devices, used, lead)
    t1 = time.perf_counter()
    r4 = lambda x: np.round(np.asarray(x, np.float64), 4)  # noqa: E731
    headings = np.asarray(Fe.heading(jnp.asarray(rec["xquat"][:, :, 0])))  # pelvis yaw, all at once
    for j, (pi, a) in enumerate(jobs):
        m = len(times[j])
        xpos, xquat, qpos, qvel = rec["xpos"][j, :m], rec["xquat"][j, :m], rec["qpos"][j, :m], rec["qvel"][j, :m]
        heading = headings[j, :m]
        a.frames = {"t": r4(times[j]), "x": r4(xpos[:, 0, 0]), "y": r4(xpos[:, 0, 1]), "heading": r4(heading),
                    "speed": r4(np.linalg.norm(qvel[:, :2], axis=1))}
        err = float(np.mean(np.linalg.norm(xpos[:, 0, :2] - paths[j], axis=1)))
        a.extra = {**a.extra, "bodies": list(H.BODY_NAMES), "body_pos": r4(xpos), "body_rot": r4(xquat),
                   "joints": list(H.JOINT_NAMES), "joint_angles": r4(qpos[:, 7:]),
                   "executor": {"kind": "pedestrian", "fps": FPS, "physics": "mujoco" if used == "native" else "mjx",
                                "fell": bool(rec["fell"][j, :m].any()), "try": int(kept[j]), "lead_in_frames": lead,
                                "mean_follow_err": round(err, 4)}}
    if timings is not None:
        timings.update(rollout=t1 - t0, unpack=time.perf_counter() - t1)
    return out


__all__ = ["BACKENDS", "backend_for", "extend_path", "lead_in", "LEAD_IN_FRAMES", "Policy", "WEIGHTS", "load_policy",
           "as_policy", "hidden_sizes", "rollout", "rollout_env_config", "resample_30hz", "retry_falls", "RETRIES",
           "RETRY_SHARED_BATCH", "track_pedestrians"]

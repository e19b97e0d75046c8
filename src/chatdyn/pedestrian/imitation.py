"""Motion imitation: the teacher of the hierarchical pedestrian controller (PULSE's route to a latent space).

PULSE (which PACER+ and this project's paper build on) does not learn its latent space by RL from scratch, as
ASE (latent.py's "skill" stage) does: it first trains an imitator that tracks reference clips frame by frame
(PHC), then distils that imitator into an encoder -> latent -> decoder with a learned prior. A path follower
steering such a decoder can only make motions of the clips' kind. This module is the first stage: the
imitation task, trained by the same PPO trainer (`TrainConfig.task = "imitate"`).

`ImitationEnv` wraps the trajectory env's physics (same humanoid, PD control, stability guards, fall test):
- reset: a reference-state start from a library frame (the trainer's init_sampling / init_max_speed draws,
  some with perturbed velocities; no fallen starts, since the reference is upright), the reference clock on
  that frame, the clip's root offset removed as the start pose's is;
- observation: proprioception, then the next reference frame against the current body (PHC's goal
  observation: position, rotation, velocity and angular-velocity differences per body, and the reference's
  own body positions and rotations), all in the pelvis' heading frame;
- reward: PHC's r = 0.5 exp(-100 e_p) + 0.3 exp(-10 e_r) + 0.1 exp(-0.1 e_v) + 0.1 exp(-0.1 e_w), with e the
  mean squared per-coordinate body position / velocity / angular velocity difference and the mean squared
  body rotation angle to the reference frame of the moment;
- termination: a fall, or a mean body distance to the reference over `EnvConfig.imitation_max_error`
  (PHC: 0.25 m); the episode is truncated (bootstrapped) at its clip's last frame or after episode_steps.

`track_clips` rolls a policy from chosen library frames with its mean action and returns PHC's metrics per
start (success, global and root-relative MPJPE, velocity error), for eval/pedestrian_imitation_eval.py.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from chatdyn.pedestrian import features as Fe
from chatdyn.pedestrian import humanoid as H
from chatdyn.pedestrian.env import EnvConfig, PedestrianEnv, State, body_velocities, select_state

NB = H.NUM_BODIES
GOAL_SIZE = NB * (3 + 6 + 3 + 3 + 3 + 6)
OBS_SIZE = Fe.PROPRIO_SIZE + GOAL_SIZE
REWARD_WEIGHTS = (0.5, 0.3, 0.1, 0.1)  # position, rotation, velocity, angular velocity (PHC)
REWARD_SCALES = (100.0, 10.0, 0.1, 0.1)


def imitation_base_config(cfg: EnvConfig) -> EnvConfig:
    """The trajectory env's config as the imitation env's physics: no fallen starts, no path deviation test."""
    return dataclasses.replace(cfg, fallen_init_prob=0.0, max_deviation=1e9)


def reference_kinematics(library, model: mujoco.MjModel | None = None) -> dict[str, np.ndarray]:
    """Per library frame, by C MuJoCo forward kinematics of our humanoid: body positions, quaternions (wxyz),
    linear and angular velocities (N, 15, 3|4), in the clip's world frame, float32."""
    m = model if model is not None else H.model()
    d = mujoco.MjData(m)
    n = library.num_frames
    out = {k: np.empty((n, NB, w), np.float32) for k, w in (("pos", 3), ("quat", 4), ("lin", 3), ("ang", 3))}
    for i in range(n):
        d.qpos[:], d.qvel[:] = library.qpos[i], library.qvel[i]
        mujoco.mj_forward(m, d)
        ang = d.cvel[1:, :3]
        out["pos"][i], out["quat"][i], out["ang"][i] = d.xpos[1:], d.xquat[1:], ang
        out["lin"][i] = d.cvel[1:, 3:] + np.cross(ang, d.xpos[1:] - d.subtree_com[1])  # as env.body_velocities
    return out


def _quat_conj(q):
    return q * jnp.array([1.0, -1.0, -1.0, -1.0])


def _quat_angle(q):
    """Rotation angle of unit quaternions (..., 4), in [0, pi]."""
    return 2.0 * jnp.arctan2(jnp.linalg.norm(q[..., 1:], axis=-1), jnp.abs(q[..., 0]))


def _quat_mul(a, b):
    w1, x1, y1, z1 = jnp.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = jnp.moveaxis(b, -1, 0)
    return jnp.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                      w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], -1)


class ImitationEnv:
    """Track library clips frame by frame; the same contract as PedestrianEnv (reset(key), step(state, a))."""

    def __init__(self, base: PedestrianEnv):
        self.base, self.cfg, self.library = base, base.cfg, base.library
        self.obs_size, self.action_size = OBS_SIZE, base.action_size
        ref = reference_kinematics(base.library, base.mj_model)
        self._ref = {k: jnp.asarray(v) for k, v in ref.items()}
        self._root_xy = jnp.asarray(base.library.qpos[:, :2], jnp.float32)
        self._next_valid = jnp.asarray(base.library.next_valid)

    def _next(self, i):
        return jnp.where(self._next_valid[i], i + 1, i)

    def _reference(self, i, off):
        r = self._ref
        return r["pos"][i] + jnp.concatenate([off, jnp.zeros(1)]), r["quat"][i], r["lin"][i], r["ang"][i]

    def _body(self, d):
        lin, ang = body_velocities(d)
        return d.xpos[1:], d.xquat[1:], lin, ang

    def _observe(self, d, i, off):
        """Proprioception and the goal: reference frame i against the body, in the pelvis' heading frame."""
        pos, quat, lin, ang = self._body(d)
        rp, rq, rl, ra = self._reference(i, off)
        Rh = Fe.yaw_mat_inv(Fe.heading(quat[0]))
        to_h = lambda v: (v @ Rh.T).reshape(-1)  # noqa: E731
        d_rot = Rh @ Fe.quat_to_mat(_quat_mul(rq, _quat_conj(quat))) @ Rh.T
        goal = jnp.concatenate([to_h(rp - pos), Fe.rot6d(d_rot).reshape(-1), to_h(rl - lin), to_h(ra - ang),
                                to_h(rp - pos[0]), Fe.rot6d(Rh @ Fe.quat_to_mat(rq)).reshape(-1)])
        prop = Fe.proprioception(pos, quat, lin, ang)
        return jnp.concatenate([prop, goal])

    def errors(self, d, i, off):
        """Against reference frame i: (mean body distance m, root-relative mean body distance m,
        mean body speed difference m/s, reward terms (4,))."""
        pos, quat, lin, ang = self._body(d)
        rp, rq, rl, ra = self._reference(i, off)
        dp = rp - pos
        dist = jnp.mean(jnp.linalg.norm(dp, axis=-1))
        local = jnp.mean(jnp.linalg.norm((rp - rp[0]) - (pos - pos[0]), axis=-1))
        theta = _quat_angle(_quat_mul(rq, _quat_conj(quat)))
        e = jnp.stack([jnp.mean(dp ** 2), jnp.mean(theta ** 2), jnp.mean((rl - lin) ** 2), jnp.mean((ra - ang) ** 2)])
        terms = jnp.exp(-jnp.asarray(REWARD_SCALES) * e)
        return dist, local, jnp.mean(jnp.linalg.norm(rl - lin, axis=-1)), terms

    def _state(self, d, frame, fallen, key):
        off = -self._root_xy[frame]  # the start pose's root is at the origin, so is the reference's
        t = jnp.zeros((), jnp.int32)
        info = {"t": t, "key": key, "ref_frame": frame, "ref_i": frame, "ref_off": off, "fallen_start": fallen,
                "amp_feat": self.base._amp_feat(d), "truncation": jnp.zeros(())}
        metrics = {"task_reward": jnp.zeros(()), "deviation": jnp.zeros(()), "fell": jnp.zeros(()),
                   "blown_up": jnp.zeros(()), "qvel_clipped": jnp.zeros(())}
        obs = self._observe(d, self._next(frame), off)
        return State(d, obs, jnp.zeros(()), jnp.zeros(()), metrics, info)

    def reset(self, key: jax.Array, path=None) -> State:
        if path is not None:
            raise ValueError("ImitationEnv follows library clips, not paths")
        k_pose, k_next = jax.random.split(key)
        qpos, qvel, fallen, frame = self.base._init_pose(k_pose)
        return self._state(self.base.start_data(qpos, qvel), frame, fallen, k_next)

    def reset_at(self, frame: jax.Array) -> State:
        """A start exactly on library frame `frame` (its velocities as recorded): for evaluation."""
        lib = self.base
        qpos = lib._ref_qpos[frame].at[:2].set(0.0)
        return self._state(lib.start_data(qpos, lib._ref_qvel[frame]), frame, jnp.zeros((), bool),
                           jax.random.PRNGKey(0))

    def step(self, state: State, action: jax.Array) -> State:
        cfg = self.cfg
        d, clipped, bad = self.base.advance(state.pipeline_state, action)
        t = state.info["t"] + 1
        i = self._next(state.info["ref_i"])  # the frame this step was to reach
        off = state.info["ref_off"]
        dist, _, _, terms = self.errors(d, i, off)
        reward = jnp.dot(jnp.asarray(REWARD_WEIGHTS), terms)
        fell = self.base._fallen(d)
        lost = dist > cfg.imitation_max_error
        trunc = (~self._next_valid[i]) | (t >= cfg.episode_steps)
        done = fell | lost | bad | trunc
        info = dict(state.info, t=t, ref_i=i, amp_feat=self.base._amp_feat(d),
                    truncation=(trunc & ~(fell | lost | bad)).astype(jnp.float32))
        metrics = {"task_reward": reward, "deviation": dist, "fell": fell.astype(jnp.float32),
                   "blown_up": bad.astype(jnp.float32), "qvel_clipped": clipped.astype(jnp.float32)}
        return State(d, self._observe(d, self._next(i), off), reward, done.astype(jnp.float32), metrics, info)


def make_imitation_env(cfg: EnvConfig = EnvConfig(), library=None) -> ImitationEnv:
    from chatdyn.pedestrian.env import make_env

    return ImitationEnv(make_env(imitation_base_config(cfg), library))


def load_imitator(path):
    """An executor.Policy of a motion imitator's weight file (`train_pedestrian.py --task imitate --export`)."""
    from pathlib import Path

    from chatdyn.errors import ChatDynError
    from chatdyn.pedestrian.env import env_config_from_dict
    from chatdyn.pedestrian.executor import Policy, mlp_io
    from chatdyn.rl import checkpoint, normalize

    path = Path(path)
    raw, meta = checkpoint.load_params(path)
    cfg = meta.get("config") or {}
    if cfg.get("task") != "imitate" or "policy" not in raw or "obs_stats" not in raw:
        raise ChatDynError(f"{path}: not a motion imitator (train one with --task imitate --export)")
    params = jax.tree_util.tree_map(jnp.asarray, raw["policy"])
    n_in, _ = mlp_io(params["mlp"])
    if n_in != OBS_SIZE:
        raise ChatDynError(f"{path}: the imitator observes {n_in} values, this code's imitation env {OBS_SIZE}")
    return Policy(params, normalize.from_stored(raw["obs_stats"]), env_config_from_dict(cfg.get("env") or {}), meta)


def track_clips(env: ImitationEnv, act, tree, stats, frames: np.ndarray, n_steps: int) -> dict[str, np.ndarray]:
    """Roll the policy's mean action (act(tree, stats, obs), executor.make_actor) from library frames `frames`
    for up to n_steps control steps each, all in one batch; per start: "steps" tracked until the episode ended,
    "ended" (0 = ran to its clip's end or n_steps, 1 = fell or lost the reference), and the means over its
    tracked steps of "mpjpe_g" (m, global), "mpjpe_l" (m, root-relative) and "vel_err" (m/s)."""
    frames = jnp.asarray(frames, jnp.int32)

    @jax.jit
    def run(tree, stats):
        s0 = jax.vmap(env.reset_at)(frames)

        def one(carry, _):
            s, alive = carry
            s2 = jax.vmap(env.step)(s, act(tree, stats, s.obs))
            g, loc, v, _ = jax.vmap(env.errors)(s2.pipeline_state, s2.info["ref_i"], s2.info["ref_off"])
            lost = (s2.done > 0) & (s2.info["truncation"] == 0)
            row = (alive, g, loc, v, alive & lost)
            go_on = alive & (s2.done == 0)
            return (select_state(go_on, s2, s), go_on), row  # a finished episode stays as it was

        _, rows = jax.lax.scan(one, (s0, jnp.ones(frames.shape, bool)), None, length=n_steps)
        return rows

    alive, g, loc, v, lost = (np.asarray(x) for x in run(tree, stats))
    steps = alive.sum(0)
    mean = lambda x: np.where(steps > 0, (x * alive).sum(0) / np.maximum(steps, 1), np.nan)  # noqa: E731
    return {"steps": steps, "ended": lost.any(0).astype(np.int32), "mpjpe_g": mean(g), "mpjpe_l": mean(loc),
            "vel_err": mean(v)}


__all__ = ["GOAL_SIZE", "OBS_SIZE", "ImitationEnv", "make_imitation_env", "imitation_base_config",
           "reference_kinematics", "load_imitator", "track_clips"]

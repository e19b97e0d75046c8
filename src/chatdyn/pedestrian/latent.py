"""Hierarchical control through a pretrained latent skill space (in the manner of ASE).

Two stages, both trained by the PPO + AMP trainer (ppo.py, `TrainConfig.hierarchy`):

1. "skill" — a low-level controller pi_L(a | proprioception, z) with z on the unit sphere S^{d-1}.
   `SkillEnv` wraps the trajectory env: its observation is the proprioception plus z (no path, no
   task slots), z is redrawn every `z_steps` control steps, and the path task is switched off (no
   task reward, no deviation termination). The reward is the AMP style reward plus an encoder
   reward max(0, z . q(window)) from an encoder head that shares the discriminator's trunk, so
   every z maps to a distinct, clip-like motion.
2. "high" — a task policy pi_H(z_raw | full observation) whose action is a raw latent; `HighLevelEnv`
   normalises it onto the sphere and lets the frozen low-level controller produce the PD targets.
   Its reward is the task reward (path following) plus the style reward of the skill stage's
   discriminator, kept frozen (as ASE does; `TrainConfig.high_disc = "frozen"`, or "train" for a
   fresh one): the low level keeps the motion inside the learned skill space and the pretrained
   critic scores it without a new adversarial game.

"pulse" is the same high level over another frozen low level: the prior and decoder of a PULSE student
(pulse.py, distilled from a direct-PD teacher), whose action is a residual r on the prior's mean and acts
through D(p, mu_p + r). Its student carries no discriminator, so a pulse run trains a fresh one (or none).

A low level (a `LowLevel` here, or a pulse.Student) gives `key` (its static shape), `low_tree()` (its frozen
arrays), `latent_dim`, `action_size` and `env` (its run's EnvConfig fields); `low_composer(key)` builds the
composition. The executor runs a high-level weight file (it carries its low level) with the same composition,
on MJX and on C MuJoCo.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from chatdyn.errors import ChatDynError
from chatdyn.pedestrian import features as Fe
from chatdyn.pedestrian.env import PHYSICS_FIELDS
from chatdyn.rl import normalize
from chatdyn.rl.networks import make_mlp

HIERARCHIES = ("direct", "skill", "high", "pulse")
LOW_LEVEL_HIERARCHIES = ("high", "pulse")  # a task policy over a frozen low level


def unit(z: jax.Array) -> jax.Array:
    """Project raw latents onto the unit sphere (a zero vector maps to the first axis)."""
    n = jnp.linalg.norm(z, axis=-1, keepdims=True)
    first = jnp.zeros_like(z).at[..., 0].set(1.0)
    return jnp.where(n > 1e-6, z / jnp.maximum(n, 1e-6), first)


def sample_z(key: jax.Array, dim: int) -> jax.Array:
    """A uniform direction on S^{dim-1}."""
    return unit(jax.random.normal(key, (dim,)))


def low_obs(obs: jax.Array, z: jax.Array) -> jax.Array:
    """The low-level observation: the proprioceptive part of an env observation and a unit latent."""
    return jnp.concatenate([obs[..., : Fe.PROPRIO_SIZE], z], axis=-1)


@dataclass(frozen=True)
class LowLevel:
    """A pretrained low-level controller (frozen): its MLP params, observation statistics, widths."""

    params: Any  # {"mlp": flax params, "log_std": ...}
    obs_stats: normalize.RunningStats
    hidden: tuple[int, ...]
    latent_dim: int
    action_size: int
    disc: Any = None  # the skill stage's discriminator + encoder params (the high level's style critic)
    env: dict | None = None  # the skill run's EnvConfig fields (None: a file that does not record them)
    disc_loss: str = "lsgan"  # the loss `disc` was trained with (TrainConfig.disc_loss): its style reward's form

    def net(self):
        return make_mlp(self.hidden, self.action_size, act="relu", out_scale=0.01)

    @property
    def key(self) -> tuple:
        return ("ase", self.hidden, self.latent_dim, self.action_size)

    def low_tree(self) -> dict:
        return {"params": self.params, "stats": self.obs_stats}


def compose_action(low_net, low_params, low_stats, obs: jax.Array, z_raw: jax.Array) -> jax.Array:
    """PD action of the low level for a raw latent (the high level's output) and the env observation."""
    return low_net.apply(low_params["mlp"], normalize.normalize(low_stats, low_obs(obs, unit(z_raw))))


def low_composer(key: tuple):
    """(compose(low_tree, obs, raw) -> PD action, width of raw) of a low level's `key`: an ASE skill
    controller (raw: a latent, normalised onto the sphere) or a PULSE prior + decoder (raw: a residual on the
    prior's mean)."""
    if key[0] == "ase":
        _, hidden, latent_dim, action_size = key
        net = make_mlp(hidden, action_size, act="relu", out_scale=0.01)
        return (lambda t, obs, raw: compose_action(net, t["params"], t["stats"], obs, raw)), latent_dim
    if key[0] == "pulse":
        from chatdyn.pedestrian import pulse

        nets = key[1]
        return (lambda t, obs, raw: pulse.prior_decode(t["params"], t["stats"], obs, raw, nets)), nets.latent_dim
    raise ChatDynError(f"low level of kind {key[0]!r}: expected 'ase' or 'pulse'")


class SkillEnv:
    """Low-level pretraining env: obs = proprioception + z; z redrawn every z_steps = (lo, hi) steps."""

    def __init__(self, base, latent_dim: int, z_steps: tuple[int, int] = (30, 150)):
        if latent_dim < 2:
            raise ChatDynError(f"latent_dim must be >= 2, got {latent_dim}")
        lo, hi = int(z_steps[0]), int(z_steps[1])
        if not 1 <= lo <= hi:
            raise ChatDynError(f"z_steps must be 1 <= lo <= hi, got {z_steps}")
        self.base, self.latent_dim, self.z_steps = base, latent_dim, (lo, hi)
        self.library = base.library
        self.cfg = base.cfg
        self.obs_size = Fe.PROPRIO_SIZE + latent_dim
        self.action_size = base.action_size

    def _hold(self, key: jax.Array) -> jax.Array:
        return jax.random.randint(key, (), self.z_steps[0], self.z_steps[1] + 1)

    def reset(self, key: jax.Array, path: jax.Array | None = None):
        k_base, k_z, k_hold = jax.random.split(key, 3)
        s = self.base.reset(k_base, path)
        z = sample_z(k_z, self.latent_dim)
        info = dict(s.info, z=z, z_timer=self._hold(k_hold))
        return dataclasses.replace(s, obs=low_obs(s.obs, z), reward=jnp.zeros(()), info=info)

    def step(self, state, action: jax.Array):
        s = self.base.step(state, action)
        k = jax.random.fold_in(state.info["key"], s.info["t"])
        k_z, k_hold = jax.random.split(k)
        timer = state.info["z_timer"] - 1
        redraw = timer <= 0
        z = jnp.where(redraw, sample_z(k_z, self.latent_dim), state.info["z"])
        timer = jnp.where(redraw, self._hold(k_hold), timer)
        info = dict(s.info, z=z, z_timer=timer)
        return dataclasses.replace(s, obs=low_obs(s.obs, z), reward=jnp.zeros(()), info=info)


class HighLevelEnv:
    """Task env for the high level: the action is a raw latent (or residual), the frozen low level acts on it."""

    def __init__(self, base, low):
        if low.action_size != base.action_size:
            raise ChatDynError(f"low-level controller acts on {low.action_size} joints, the env has {base.action_size}")
        self.base, self.low = base, low
        self.library = base.library
        self.cfg = base.cfg
        self.obs_size = base.obs_size
        self._compose, self.action_size = low_composer(low.key)
        self._low_tree = low.low_tree()

    def reset(self, key: jax.Array, path: jax.Array | None = None):
        return self.base.reset(key, path)

    def step(self, state, action: jax.Array):
        return self.base.step(state, self._compose(self._low_tree, state.obs, action))


def skill_base_config(env_cfg):
    """The trajectory env's config for skill pretraining: no deviation termination (there is no path task)."""
    return dataclasses.replace(env_cfg, max_deviation=1e9)


# What a latent means depends on these: the PD targets' offset and rate, and the physics the skills were learned in.
LOW_LEVEL_ENV_FIELDS = ("pd_offset", "control_hz", *PHYSICS_FIELDS)


def check_low_level_env(low, env_cfg, where: str) -> None:
    """Refuse a high-level env whose action meaning or physics differs from its low level's skill run."""
    if low.env is None:
        return
    diff = [f for f in LOW_LEVEL_ENV_FIELDS if f in low.env and low.env[f] != getattr(env_cfg, f)]
    if diff:
        raise ChatDynError(f"{where}: its skills were trained with env "
                           + ", ".join(f"{f}={low.env[f]!r}" for f in diff) + "; this run has "
                           + ", ".join(f"{f}={getattr(env_cfg, f)!r}" for f in diff)
                           + " (pass " + " ".join(f"--env {f}={low.env[f]}" for f in diff) + ")")


def load_low_level(path: str | Path) -> LowLevel:
    """A low-level weight file written by `train_pedestrian.py --hierarchy skill --export`."""
    from chatdyn.rl import checkpoint

    path = Path(path)
    if not path.exists():
        raise ChatDynError(f"{path}: no such low-level controller file")
    raw, meta = checkpoint.load_params(path)
    cfg = meta.get("config") or {}
    if cfg.get("hierarchy") != "skill" or "policy" not in raw or "obs_stats" not in raw:
        raise ChatDynError(f"{path}: not a low-level skill controller (train one with --hierarchy skill)")
    return dataclasses.replace(low_level_from(raw, cfg.get("latent_dim"), str(path)), env=cfg.get("env"),
                               disc_loss=cfg.get("disc_loss", "lsgan"))


def low_level_from(raw: dict, latent_dim: int | None, where: str) -> LowLevel:
    """A LowLevel from its stored form ({"policy", "obs_stats"[, "disc"]}: a skill export, or the "low"
    entry of a high-level export); latent_dim None: read from the input width."""
    from chatdyn.pedestrian.executor import hidden_sizes, mlp_io

    params = jax.tree_util.tree_map(jnp.asarray, raw["policy"])
    n_in, n_out = mlp_io(params["mlp"])
    latent_dim = int(n_in - Fe.PROPRIO_SIZE if latent_dim is None else latent_dim)
    if n_in != Fe.PROPRIO_SIZE + latent_dim:
        raise ChatDynError(f"{where}: low-level input width {n_in} != proprioception {Fe.PROPRIO_SIZE} + latent {latent_dim}")
    disc = jax.tree_util.tree_map(jnp.asarray, raw["disc"]) if "disc" in raw else None
    return LowLevel(params, normalize.from_stored(raw["obs_stats"]), hidden_sizes(params["mlp"]), latent_dim, n_out, disc)


def low_level_payload(low: LowLevel) -> dict:
    """The low level as stored inside a high-level weight file (self-contained for the executor)."""
    return {"policy": low.params, "obs_stats": normalize.to_stored(low.obs_stats)}


__all__ = ["HIERARCHIES", "LOW_LEVEL_HIERARCHIES", "low_composer", "unit", "sample_z", "low_obs", "LowLevel",
           "compose_action", "SkillEnv", "HighLevelEnv", "skill_base_config", "LOW_LEVEL_ENV_FIELDS",
           "check_low_level_env", "load_low_level", "low_level_from", "low_level_payload"]

"""PPO + AMP for the pedestrian environment: one jit-compiled iteration (rollout scan + updates).

`make_train(config)` returns a Trainer; `trainer.train(key, ckpt_dir=..., minutes=...)` runs
iterations, checkpointing every `checkpoint_every` and resuming from the newest checkpoint.
Reward: R = w_task * exp(-2 |p_hat - p|) + w_amp * AMP style reward (+ w_enc * the skill encoder's
reward when pretraining a low-level controller; see latent.py and `TrainConfig.hierarchy`).

Checkpoints keep everything a resume needs (parameters, Adam moments, observation statistics,
PRNG key, iteration) with the moments stored as bfloat16: with the "full" sizes (policy 1024-512 as
in AMP, value and discriminator 512-256) that is about 10 MB, small enough to bring back from a
GPU call (one $OUT file; kept out of git, train/checkpoints/ is ignored). The paper's 2048-1024 policy ("paper" config, value and discriminator 1024-512) makes
about 33 MB.

With `disc_replay` > 0 the discriminator also sees past policy samples (AMP's replay buffer, kept
per env beside the AMP window history, not checkpointed: a resume starts it afresh).

Non-finite samples (a simulation the env could not save) are masked out of the losses, the
observation statistics and the discriminator, counted in the metrics (`nonfinite`), and their envs
reset; a non-finite loss stops training with an error before anything is checkpointed.

Data parallel over the devices of a mesh (chatdyn.parallel; all visible devices by default, a mesh
of one on one device): every device steps num_envs / D envs and keeps its rollout shard; each
minibatch is split over the devices, PPO gradients are summed from per-device shares of the
minibatch means (advantage normalisation and the valid count taken over the whole minibatch),
discriminator gradients and metrics averaged, observation statistics merged from all shards, so
the Learner (what is checkpointed) stays identical on every device and has the same layout for
any device count.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from chatdyn import parallel as par
from chatdyn.errors import ChatDynError
from chatdyn.pedestrian import amp
from chatdyn.pedestrian import features as Fe
from chatdyn.pedestrian.env import (EnvConfig, PedestrianEnv, env_config_from_dict, make_env, select_state,
                                   where_batch)
from chatdyn.rl import checkpoint, normalize
from chatdyn.rl.loop import run_iterations
from chatdyn.rl.networks import make_mlp


@dataclass(frozen=True)
class TrainConfig:
    num_envs: int = 4096
    rollout_len: int = 32
    update_epochs: int = 4
    num_minibatches: int = 8
    # AMP's rates. With the small fixed-ish std (exp(-2.9) = 0.055) a mean shift of 0.01 per action
    # already moves the 28-D log-ratio by ~1: at 1e-4 over half of all samples hit the PPO clip
    # (measured, 64 envs on CPU). The value net learns at 5x the policy rate.
    learning_rate: float = 2e-5
    disc_learning_rate: float = 1e-5
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    value_coef: float = 2.5
    entropy_coef: float = 0.0
    max_grad_norm: float = 1.0
    init_log_std: float = -2.9  # AMP's fixed-ish exploration noise
    policy_hidden: tuple[int, ...] = (1024, 512)
    policy_activation: str = "relu"  # "silu" to warm-start a pulse high level from its student's encoder
    value_hidden: tuple[int, ...] = (512, 256)
    disc_hidden: tuple[int, ...] = (512, 256)
    amp_window: int = 2
    disc_grad_penalty: float = 5.0
    # "lsgan" (AMP's, every run so far) or "logistic" (IsaacGymEnvs/ASE/PACER's); see amp.py. The LSGAN
    # style reward is 0 and flat wherever D(policy) <= -1, where the runs sat (style reward ~0.1).
    disc_loss: str = "lsgan"
    # mirror symmetry (Yu et al. 2018): adds mirror_weight * |mu(o) - M_a mu(M_o o)|^2 to the policy loss, so the
    # action for the reflected observation is the reflected action (features.observation_mirror/action_mirror).
    # Direct PD control only. 0 = off (every run so far); the shipped policy runs lopsided above 2 m/s.
    mirror_weight: float = 0.0
    w_task: float = 0.5
    # style first: the task weight ramps 0 -> w_task over this many iterations from iteration 0
    # (0 = off). Run 2 (1582 iterations) let the task reward shape the gait while the discriminator
    # had already won; a from-scratch run can learn the clips' motion before it is asked to follow.
    task_warmup: int = 0
    w_amp: float = 0.5
    use_amp: bool = True
    # hierarchical control (latent.py): "direct" = PD targets from the task policy (plain AMP);
    # "skill" = pretrain a low-level controller on a latent skill space (style + encoder reward);
    # "high" = a task policy that outputs latents for the frozen low level in `low_level` (a file);
    # "pulse" = a task policy that outputs a residual on the prior's mean of the PULSE student in `low_level`
    # (pulse.py; the student has no discriminator: AMP trains a fresh one, or use_amp=False)
    hierarchy: str = "direct"
    # "follow" = the trajectory-following task; "imitate" = track the library's clips frame by frame
    # (imitation.py: the motion-imitation teacher of PULSE's route to a latent space; direct PD control)
    task: str = "follow"
    latent_dim: int = 32
    z_steps: tuple[int, int] = (30, 150)  # control steps a skill latent is held (1-5 s)
    w_enc: float = 0.5
    low_level: str = ""
    high_disc: str = "frozen"  # "high": the skill stage's discriminator, frozen; "train": a fresh one
    # paths from the planner's pedestrian plans in the training mix (plan_paths.py; a share
    # env.plan_path_prob of the episodes); 0 = random smooth paths only
    plan_paths: int = 256
    # AMP's replay of past policy samples for the discriminator: each env keeps `disc_replay` windows
    # from earlier rollouts (one per iteration, ring; not checkpointed) and a `disc_replay_frac` share
    # of every discriminator minibatch's policy side is drawn from them (0 = current samples only)
    disc_replay: int = 0
    disc_replay_frac: float = 0.5
    # how the discriminator's expert windows are drawn: "frame" = every window of the library alike
    # (the shared library is 65 % long walks at 0.8-0.9 m/s, 2.7 % jog/run frames, so the style
    # reward pulls fast paths down to a walk: E_f 1.2 m on held-out paths of 2-2.5 m/s mean speed at
    # iteration 2548); "clip" = every clip alike, windows uniform within it (the AMP motion library's
    # default of equal motion weights; iterations 2549-3044 trained with it halved that lag);
    # "mixed" = half of each (not trained yet: meant to give slow walks back some of their share)
    expert_sampling: str = "frame"
    # iterations from 0 in which the policy is held (its updates and optimiser state left as they are)
    # while the value net and the discriminator learn: for a run warm-started from an exported policy
    # (`warm_start_from`), which carries neither, so that a random critic does not steer it at first
    policy_warmup: int = 0
    # > 0: keep an exponential moving average of the policy's weights (once an iteration; the rollouts still use
    # the current policy) and export it. Exports of one run 676 iterations apart, with flat training figures, followed
    # at 0.117 and 0.135 m (session 32); averaging the distiller's weights this way cut its exports' E_f by 17 %.
    policy_ema: float = 0.0
    checkpoint_every: int = 50
    seed: int = 0
    env: EnvConfig = field(default_factory=EnvConfig)


TINY = TrainConfig(num_envs=4, rollout_len=4, update_epochs=1, num_minibatches=2, policy_hidden=(32, 32),
                   value_hidden=(32, 32), disc_hidden=(32,), checkpoint_every=1, learning_rate=1e-3, plan_paths=0,
                   disc_learning_rate=1e-3, init_log_std=-1.0, env=EnvConfig(episode_steps=20, traj_points=4))
FULL = TrainConfig()
PAPER = TrainConfig(policy_hidden=(2048, 1024), value_hidden=(1024, 512), disc_hidden=(1024, 512))
CONFIGS = {"tiny": TINY, "full": FULL, "paper": PAPER}
LOSS_KEYS = ("policy_loss", "value_loss", "disc_loss")
TASKS = ("follow", "imitate")


def expert_window_weights(library, starts: np.ndarray, mode: str) -> np.ndarray:
    """Probabilities of the AMP window `starts` (frame indices into the library) under `mode`
    (TrainConfig.expert_sampling)."""
    from chatdyn.pedestrian.motion.library import sampling_weights

    try:
        return sampling_weights(np.asarray(library.clip_id)[starts], mode)
    except ValueError as e:
        raise ChatDynError(f"expert_sampling: {e}") from None


def mirror_loss(mean_fn: Callable, obs_stats, obs: jax.Array, weight: jax.Array, obs_mirror, act_mirror,
                mean: jax.Array | None = None) -> jax.Array:
    """Weighted mean over samples of |mu(o) - M_a mu(M_o o)|^2 (TrainConfig.mirror_weight): `mean_fn` maps
    normalised observations to action means (`mean`: mu(o), when already computed); the raw observation is
    reflected, then normalised."""
    mean = mean_fn(normalize.normalize(obs_stats, obs)) if mean is None else mean
    mean_m = mean_fn(normalize.normalize(obs_stats, obs[:, obs_mirror[0]] * obs_mirror[1]))
    err = jnp.sum((mean - mean_m[:, act_mirror[0]] * act_mirror[1]) ** 2, axis=-1)
    return jnp.sum(weight * err) / jnp.maximum(jnp.sum(weight), 1.0)


def start_windows(cur: jax.Array, ref_frame: jax.Array, fallen: jax.Array, expert_norm: jax.Array,
                  clip_first: jax.Array, window: int) -> jax.Array:
    """AMP windows (B, window, F) of fresh starts, normalised features: the start's own feature last,
    before it the clip's frames that led to the start frame (clamped at the clip's first frame), as
    the AMP reference implementation fills a reference start's history; fallen starts have no past
    motion and repeat their own feature. A window of repeated frames shows a body frozen in mid-stride,
    which the discriminator scores as fake: with windows longer than 2 frames that would be a good
    share of every short episode."""
    past = ref_frame[:, None] + jnp.arange(-(window - 1), 0)[None, :]
    past = jnp.maximum(past, clip_first[ref_frame][:, None])
    hist = jnp.where(fallen[:, None, None], cur[:, None], expert_norm[past])
    return jnp.concatenate([hist, cur[:, None]], axis=1)


class TrainingError(ChatDynError):
    """Training produced non-finite losses; nothing was checkpointed from that iteration on."""


def _compact(keypath: str) -> bool:
    """Optimizer moments are stored as bfloat16 in checkpoints (parameters stay float32)."""
    return keypath.startswith(".opt_")


def reward_weights(cfg: TrainConfig, iteration) -> tuple[jax.Array, float]:
    """(task, style) weights at an iteration: the task weight ramps in over cfg.task_warmup iterations."""
    if cfg.task_warmup <= 0:
        return jnp.asarray(cfg.w_task, jnp.float32), cfg.w_amp
    ramp = jnp.clip(jnp.asarray(iteration, jnp.float32) / cfg.task_warmup, 0.0, 1.0)
    return cfg.w_task * ramp, cfg.w_amp


def compute_gae(reward, value, v_next, done, trunc, gamma: float, lam: float):
    """Advantages and returns (T, B) of a rollout whose envs reset when `done`.

    Unlike Brax's `ppo.losses.compute_gae` (tested equal where no episode is cut by the time
    limit), a truncated step is bootstrapped from v_next, the value of the state the env reached
    before its reset, instead of being dropped (its reward is real; only the episode was cut)."""
    terminal = done * (1.0 - trunc)
    delta = reward + gamma * (1.0 - terminal) * v_next - value

    def back(adv, x):
        d, dn = x
        adv = d + gamma * lam * (1.0 - dn) * adv
        return adv, adv

    _, adv = jax.lax.scan(back, jnp.zeros_like(value[0]), (delta, done), reverse=True)
    return adv, adv + value


def _gauss_logp(mean, log_std, x):
    return jnp.sum(-0.5 * ((x - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi), axis=-1)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Learner:
    """Everything that is checkpointed (the env batch is not: resume starts fresh episodes)."""

    policy: Any
    value: Any
    disc: Any
    opt_policy: Any
    opt_value: Any
    opt_disc: Any
    obs_stats: normalize.RunningStats
    key: jax.Array
    iteration: jax.Array
    policy_avg: Any = None  # the policy's moving average when policy_ema > 0 (what is exported), else None

    @property
    def export_policy(self):
        """The weights an export ships: the moving average when the run keeps one, else the policy."""
        return self.policy if self.policy_avg is None else self.policy_avg


# restores a checkpoint across a change of policy_ema between calls (checkpoint.restore_file)
AVERAGE = ("policy_avg", lambda learner: learner.policy)


@dataclass(frozen=True)
class Trainer:
    config: TrainConfig
    env: PedestrianEnv
    init: Callable
    init_envs: Callable
    iteration: Callable  # (learner, env_state, hist) -> (learner, env_state, hist, metrics)
    policy_net: Any
    expert_feats: np.ndarray
    mesh: Any = None  # the devices `iteration` runs on (data parallel)

    def place(self, learner: "Learner", env_state=None, hist=None):
        """The learner replicated and the env batch split over the mesh (what `iteration` takes)."""
        learner = par.replicate(learner, self.mesh)
        if env_state is None:
            return learner
        return learner, par.shard(env_state, self.mesh), par.shard(hist, self.mesh)

    def save(self, ckpt_dir: str, learner: "Learner", keep: int = 2) -> None:
        learner = par.to_host(learner)  # every process joins the gather; the first writes
        if jax.process_index() != 0:
            return
        checkpoint.save(ckpt_dir, int(learner.iteration), learner, config=self.config, keep=keep, compact=_compact,
                        extra={"env_steps": int(learner.iteration) * self.config.num_envs * self.config.rollout_len})

    def train(self, key: jax.Array | None = None, ckpt_dir: str | None = None, minutes: float | None = None,
              iterations: int | None = None, log: Callable[[dict], None] | None = None, keep: int = 2,
              warm_start: Callable[["Learner"], "Learner"] | None = None):
        """warm_start: applied to the fresh learner when ckpt_dir holds no checkpoint (see warm_start_from)."""
        cfg = self.config
        key = jax.random.PRNGKey(cfg.seed) if key is None else key
        learner = self.init(key)
        if ckpt_dir and checkpoint.latest_step(ckpt_dir) is not None:
            learner, _, _, _ = checkpoint.restore(ckpt_dir, learner, optional=AVERAGE)
            learner = jax.tree_util.tree_map(jnp.asarray, learner)
        elif warm_start is not None:
            learner = warm_start(learner)
        k_env = jax.random.fold_in(learner.key, int(learner.iteration))
        env_state, hist = self.init_envs(k_env)
        learner = par.replicate(learner, self.mesh)

        def step(carry):
            learner, env_state, hist = carry
            learner, env_state, hist, metrics = self.iteration(learner, env_state, hist)
            return (learner, env_state, hist), metrics

        save = (lambda c: self.save(ckpt_dir, c[0], keep)) if ckpt_dir else None
        (learner, _, _), history = run_iterations(
            step, (learner, env_state, hist), iteration_of=lambda c: c[0].iteration, save=save,
            every=cfg.checkpoint_every, finite_keys=LOSS_KEYS, error=TrainingError, minutes=minutes,
            iterations=iterations, log=log, where=ckpt_dir)
        return learner, history


def _nets(cfg: TrainConfig, action_size: int):
    # a high level's raw latent is normalised onto the sphere: a near-zero initial mean would leave its
    # direction to the exploration noise (a new skill every step); a unit-scale head keeps it smooth in obs
    policy_net = make_mlp(cfg.policy_hidden, action_size, act=cfg.policy_activation,
                          out_scale=1.0 if cfg.hierarchy == "high" else 0.01)
    value_net = make_mlp(cfg.value_hidden, 1, act="relu")
    disc_net = amp.make_discriminator(cfg.disc_hidden, disc_outputs(cfg))
    clip = optax.clip_by_global_norm(cfg.max_grad_norm)
    tx_p = optax.chain(clip, optax.adam(cfg.learning_rate))
    tx_v = optax.chain(clip, optax.adam(cfg.learning_rate * 5))
    tx_d = optax.chain(clip, optax.adam(cfg.disc_learning_rate))
    return policy_net, value_net, disc_net, tx_p, tx_v, tx_d


def obs_size_of(env_cfg: EnvConfig) -> int:
    from chatdyn.pedestrian import features as Fe

    return Fe.PROPRIO_SIZE + 2 * env_cfg.traj_points + env_cfg.task_slots + env_cfg.task_kinds


def sizes_of(cfg: TrainConfig) -> tuple[int, int]:
    """(observation, action) widths of the policy a config trains."""
    from chatdyn.pedestrian import features as Fe
    from chatdyn.pedestrian import humanoid as H

    if cfg.task == "imitate":
        from chatdyn.pedestrian.imitation import OBS_SIZE

        return OBS_SIZE, H.NUM_JOINTS
    if cfg.hierarchy == "skill":
        return Fe.PROPRIO_SIZE + cfg.latent_dim, H.NUM_JOINTS
    if cfg.hierarchy in ("high", "pulse"):
        return obs_size_of(cfg.env), cfg.latent_dim
    return obs_size_of(cfg.env), H.NUM_JOINTS


def frozen_disc(cfg: TrainConfig) -> bool:
    """A high level scored by the skill stage's discriminator, which it does not train."""
    return cfg.hierarchy == "high" and cfg.high_disc == "frozen"


def disc_outputs(cfg: TrainConfig) -> int:
    """The discriminator's heads: its logit, plus the skill encoder's latent when pretraining skills
    (and when a high level reuses that discriminator)."""
    return 1 + (cfg.latent_dim if cfg.hierarchy == "skill" or frozen_disc(cfg) else 0)


def make_env_for(cfg: TrainConfig):
    """The env a config trains on: the trajectory env, or its skill / high-level wrapper."""
    from chatdyn.pedestrian import latent

    if cfg.hierarchy not in latent.HIERARCHIES:
        raise ChatDynError(f"hierarchy {cfg.hierarchy!r}: expected one of {', '.join(latent.HIERARCHIES)}")
    if cfg.task not in TASKS:
        raise ChatDynError(f"task {cfg.task!r}: expected one of {', '.join(TASKS)}")
    if cfg.task == "imitate":
        if cfg.hierarchy != "direct":
            raise ChatDynError(f"task 'imitate' trains a direct-PD imitator, not hierarchy {cfg.hierarchy!r}")
        from chatdyn.pedestrian.imitation import make_imitation_env

        return make_imitation_env(cfg.env)
    if cfg.hierarchy == "skill":
        return latent.SkillEnv(make_env(latent.skill_base_config(cfg.env)), cfg.latent_dim, cfg.z_steps)
    if cfg.high_disc not in ("frozen", "train"):
        raise ChatDynError(f"high_disc {cfg.high_disc!r}: expected 'frozen' or 'train'")
    if cfg.hierarchy in latent.LOW_LEVEL_HIERARCHIES:
        if not cfg.low_level:
            raise ChatDynError(f"hierarchy {cfg.hierarchy!r} needs low_level: the weight file of a "
                               + ("--hierarchy skill run" if cfg.hierarchy == "high" else "distilled PULSE student"))
        low = _low_level_of(cfg)
        if low.latent_dim != cfg.latent_dim:
            raise ChatDynError(f"{cfg.low_level}: latent_dim {low.latent_dim}, the config says {cfg.latent_dim}")
        latent.check_low_level_env(low, cfg.env, cfg.low_level)
        return latent.HighLevelEnv(make_env(cfg.env, path_pool=_path_pool(cfg)), low)
    return make_env(cfg.env, path_pool=_path_pool(cfg))


def _low_level_of(cfg: TrainConfig):
    """The frozen low level a "high" or "pulse" config names."""
    from chatdyn.pedestrian import latent, pulse

    return latent.load_low_level(cfg.low_level) if cfg.hierarchy == "high" else pulse.load_student(cfg.low_level)


def _path_pool(cfg: TrainConfig):
    """The planner-path pool of a config (None when it trains on random paths only); deterministic."""
    if cfg.plan_paths <= 0 or cfg.env.plan_path_prob <= 0:
        return None
    from chatdyn.pedestrian.env import path_len_of
    from chatdyn.pedestrian.plan_paths import planner_paths

    return planner_paths(cfg.plan_paths, path_len_of(cfg.env), seed=cfg.seed)


def init_learner(cfg: TrainConfig, key: jax.Array, obs_size: int, action_size: int, disc_in: int) -> Learner:
    policy_net, value_net, disc_net, tx_p, tx_v, tx_d = _nets(cfg, action_size)
    kp, kv, kd, kn = jax.random.split(key, 4)
    obs0 = jnp.zeros((1, obs_size))
    pp = {"mlp": policy_net.init(kp, obs0), "log_std": jnp.full((action_size,), cfg.init_log_std)}
    vp = value_net.init(kv, obs0)
    dp = disc_net.init(kd, jnp.zeros((1, disc_in)))
    learner = Learner(pp, vp, dp, tx_p.init(pp), tx_v.init(vp), tx_d.init(dp), normalize.init(obs_size),
                      kn, jnp.zeros((), jnp.int32), pp if cfg.policy_ema > 0 else None)
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x).astype(jnp.asarray(x).dtype), learner)


def warm_start_from(policy, cfg: TrainConfig) -> Callable[[Learner], Learner]:
    """A `Trainer.train` warm start that puts an exported policy (executor.Policy: weights and
    observation statistics) into a fresh learner; value net and discriminator start fresh (hold the
    policy for `cfg.policy_warmup` iterations while they learn). The export must have this config's
    policy layout, action meaning (pd_offset, control_hz) and observed path (traj_points, traj_stride).
    A "pulse" run starts from a policy over its own low level: a path follower's student (pulse.as_policy: its
    encoder; policy_hidden and policy_activation as the encoder's) or an export of a pulse run on that student."""
    if cfg.hierarchy == "pulse":
        _check_same_low_level(policy, cfg)
    elif cfg.hierarchy != "direct" or policy.low is not None:
        raise ChatDynError("warm start: only direct-PD policies (hierarchy 'direct') and pulse high levels can be "
                           "warm-started")
    if policy.activation != cfg.policy_activation:
        raise ChatDynError(f"warm start: the export's MLP has activation {policy.activation!r}, this config "
                           f"{cfg.policy_activation!r} (--set policy_activation={policy.activation})")
    for f in ("pd_offset", "traj_points", "traj_stride", "control_hz"):
        if getattr(policy.env_config, f) != getattr(cfg.env, f):
            raise ChatDynError(f"warm start: the export has env {f}={getattr(policy.env_config, f)!r}, this run "
                               f"{getattr(cfg.env, f)!r}")

    new = jax.tree_util.tree_map(jnp.asarray, policy.params)
    obs_size, action_size = sizes_of(cfg)
    if "log_std" not in new:  # a student's encoder: PPO's exploration noise starts at the config's
        new = dict(new, log_std=jnp.full((action_size,), cfg.init_log_std))
    want = jax.eval_shape(lambda k: init_learner(cfg, k, obs_size, action_size, 1).policy, jax.random.PRNGKey(0))
    if jax.tree_util.tree_structure(new) != jax.tree_util.tree_structure(want) or any(
            a.shape != b.shape for a, b in zip(jax.tree.leaves(new), jax.tree.leaves(want))):
        raise ChatDynError(f"warm start: the export's policy layout differs from this config's (policy_hidden "
                           f"{cfg.policy_hidden}, {obs_size} observations -> {action_size} actions)")
    stats = jax.tree_util.tree_map(jnp.asarray, normalize.from_stored(policy.obs_stats))
    if stats.mean.shape != (obs_size,):
        raise ChatDynError(f"warm start: the export's observation statistics have shape {stats.mean.shape}, "
                           f"this env observes {obs_size} values")
    tx_p = _nets(cfg, action_size)[3]

    def apply(learner: Learner) -> Learner:
        return dataclasses.replace(learner, policy=new, opt_policy=tx_p.init(new), obs_stats=stats,
                                   policy_avg=None if learner.policy_avg is None else new)
    return apply


def _check_same_low_level(policy, cfg: TrainConfig) -> None:
    """A pulse warm start's policy must act through the very student this run trains over."""
    low = _low_level_of(cfg)
    if policy.low is None or policy.low_key != low.key or any(
            not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(policy.low.params), jax.tree.leaves(low.params))):
        raise ChatDynError(f"warm start: the policy does not act through the student in low_level ({cfg.low_level}); "
                           "start from that student (its file) or from a pulse export over it")


def config_from_dict(d: dict) -> TrainConfig:
    """A TrainConfig back from its JSON form (lists -> tuples, nested env); unknown keys are ignored."""
    tf = TrainConfig.__dataclass_fields__
    tup = lambda v: tuple(v) if isinstance(v, list) else v  # noqa: E731
    return TrainConfig(**{k: tup(v) for k, v in d.items() if k in tf and k != "env"},
                       env=env_config_from_dict(d.get("env") or {}))


def restore_checkpoint_file(path) -> tuple[Learner, int, dict, dict]:
    """(learner, step, config dict, extra) of one checkpoint file, its layout rebuilt from its own config."""
    from chatdyn.pedestrian import features as Fe

    cfg_dict, _ = checkpoint.read_config(path)
    cfg = config_from_dict(cfg_dict)
    template = init_learner(cfg, jax.random.PRNGKey(0), *sizes_of(cfg), cfg.amp_window * Fe.AMP_FEATURE_SIZE)
    learner, step, config, extra = checkpoint.restore_file(path, template, optional=AVERAGE)
    return jax.tree_util.tree_map(jnp.asarray, learner), step, config, extra


def make_train(config: TrainConfig = FULL, env: PedestrianEnv | None = None, devices=None) -> Trainer:
    """The Trainer; `devices` (a count, a device list or a Mesh; None = all visible) run it data
    parallel: num_envs must be a multiple of their number."""
    cfg = config
    amp.check_disc_loss(cfg.disc_loss)  # before the env is built: a wrong word fails at once
    mesh = par.make_mesh(devices)
    D = par.size(mesh)
    B_all, T, W = cfg.num_envs, cfg.rollout_len, cfg.amp_window
    B = par.check_divisible("num_envs", B_all, mesh)  # envs on each device
    n_mb = cfg.num_minibatches
    if (B_all * T) % n_mb:
        raise ValueError(f"num_envs * rollout_len ({B_all * T}) must divide into {n_mb} minibatches")
    if (B * T) % n_mb:
        raise par.DeviceCountError(f"num_envs / devices * rollout_len ({B} * {T}) must divide into {n_mb} "
                                   f"minibatches; use fewer devices or more envs")
    env = env if env is not None else make_env_for(cfg)
    skill = cfg.hierarchy == "skill"
    if cfg.mirror_weight > 0 and cfg.task != "follow":
        raise ChatDynError(f"mirror_weight: the mirror of task {cfg.task!r}'s observation is not defined")
    if not 0.0 <= cfg.policy_ema < 1.0:
        raise ChatDynError(f"policy_ema must be in [0, 1) (got {cfg.policy_ema})")
    if cfg.mirror_weight < 0 or (cfg.mirror_weight > 0 and cfg.hierarchy != "direct"):
        raise ChatDynError(f"mirror_weight {cfg.mirror_weight}: must be >= 0, and > 0 only with direct PD control "
                           f"(hierarchy {cfg.hierarchy!r}: a latent has no mirror)")
    obs_mirror = tuple(map(jnp.asarray, Fe.observation_mirror(cfg.env.traj_points,
                                                              cfg.env.task_slots + cfg.env.task_kinds)))
    act_mirror = tuple(map(jnp.asarray, Fe.action_mirror()))
    R = int(cfg.disc_replay)
    if R < 0 or not 0.0 <= cfg.disc_replay_frac <= 1.0:
        raise ChatDynError(f"disc_replay must be >= 0 and disc_replay_frac in [0, 1], got {R}, {cfg.disc_replay_frac}")
    mb = B * T // n_mb  # this device's share of a minibatch
    lib = _library_of(env)
    expert = amp.expert_features(lib)
    feat_mean = jnp.asarray(expert.mean(0))
    feat_std = jnp.asarray(expert.std(0) + 1e-3)
    expert_norm = jnp.asarray((expert - expert.mean(0)) / (expert.std(0) + 1e-3))
    starts_np = lib.window_starts(W)
    starts = jnp.asarray(starts_np)
    start_p = jnp.asarray(expert_window_weights(lib, starts_np, cfg.expert_sampling))
    F = expert.shape[1]
    clip_first = jnp.asarray(lib.clip_start[lib.clip_id], jnp.int32)  # each frame's clip's first frame

    policy_net, value_net, disc_net, tx_p, tx_v, tx_d = _nets(cfg, env.action_size)
    v_reset, v_step = jax.vmap(env.reset), jax.vmap(env.step)

    frozen = frozen_disc(cfg)
    if frozen:
        low_disc = getattr(getattr(env, "low", None), "disc", None)
        if low_disc is None:
            raise ChatDynError(f"{cfg.low_level}: the low-level file has no discriminator to score the high level "
                               "(re-export the skill run, or set high_disc='train')")
        probe = init_learner(cfg, jax.random.PRNGKey(0), env.obs_size, env.action_size, W * F).disc
        if jax.tree_util.tree_structure(probe) != jax.tree_util.tree_structure(low_disc) or any(
                a.shape != b.shape for a, b in zip(jax.tree.leaves(probe), jax.tree.leaves(low_disc))):
            raise ChatDynError(f"{cfg.low_level}: its discriminator does not have this config's layout "
                               f"(disc_hidden {cfg.disc_hidden}, latent_dim {cfg.latent_dim}, amp_window {cfg.amp_window})")
        low_loss = env.low.disc_loss
        if low_loss != cfg.disc_loss:
            raise ChatDynError(f"{cfg.low_level}: its discriminator was trained with disc_loss {low_loss!r}, "
                               f"this config scores with {cfg.disc_loss!r} (set --set disc_loss={low_loss})")

    def init(key):
        learner = init_learner(cfg, key, env.obs_size, env.action_size, W * F)
        if frozen:
            learner = dataclasses.replace(learner, disc=jax.tree_util.tree_map(jnp.asarray, low_disc))
        return learner

    def norm_feat(f):
        return (f - feat_mean) / feat_std

    def fresh_windows(s):
        return start_windows(norm_feat(s.info["amp_feat"]), s.info["ref_frame"], s.info["fallen_start"],
                             expert_norm, clip_first, W)

    @partial(jax.jit, out_shardings=par.sharding(mesh))
    def init_envs(key):  # all envs, split over the devices
        s = v_reset(jax.random.split(key, B_all))
        win = fresh_windows(s)
        hist = {"win": win}  # AMP windows; with R, also the replay ring
        if R:  # the replay starts filled with the start windows (valid samples of the start poses)
            hist["replay"] = jnp.repeat(win.reshape(B_all, 1, -1), R, axis=1)
        return s, hist

    def policy_dist(pp, obs_n):
        return policy_net.apply(pp["mlp"], obs_n), pp["log_std"]

    def rollout(learner, env_state, hist, key):
        """All envs (the whole batch: XLA's partitioner splits it over the devices of the mesh)."""
        nb = hist["win"].shape[0]
        k_pool, k_act = jax.random.split(key)
        pool = v_reset(jax.random.split(k_pool, nb))  # fresh starts for envs that finish in this rollout
        pool_hist = fresh_windows(pool)

        def one(carry, k):
            s, h = carry
            obs = jnp.nan_to_num(s.obs, nan=0.0, posinf=0.0, neginf=0.0)
            obs_n = normalize.normalize(learner.obs_stats, obs)
            mean, log_std = policy_dist(learner.policy, obs_n)
            a = mean + jnp.exp(log_std) * jax.random.normal(k, mean.shape)
            logp = _gauss_logp(mean, log_std, a)
            v = value_net.apply(learner.value, obs_n)[:, 0]
            s2 = v_step(s, a)
            h2 = jnp.concatenate([h[:, 1:], norm_feat(s2.info["amp_feat"])[:, None]], axis=1)
            obs2 = jnp.nan_to_num(s2.obs, nan=0.0, posinf=0.0, neginf=0.0)
            v_next = value_net.apply(learner.value, normalize.normalize(learner.obs_stats, obs2))[:, 0]
            # the env freezes blown-up states, so this should stay all true; if not, mask and reset
            valid = (jnp.all(jnp.isfinite(s.obs), 1) & jnp.all(jnp.isfinite(s2.obs), 1) & jnp.isfinite(s2.reward)
                     & jnp.all(jnp.isfinite(h2), (1, 2)) & jnp.all(jnp.isfinite(a), 1) & jnp.isfinite(v_next))
            zero = lambda x: jnp.where(valid.reshape((-1,) + (1,) * (x.ndim - 1)), x, 0.0)  # noqa: E731
            tr = {"obs": obs, "action": zero(a), "logp": zero(logp), "value": zero(v), "v_next": zero(v_next),
                  "r_task": zero(s2.reward), "done": jnp.where(valid, s2.done, 1.0),
                  "trunc": jnp.where(valid, s2.info["truncation"], 0.0), "amp": zero(h2.reshape(nb, -1)),
                  "valid": valid.astype(jnp.float32), "deviation": zero(s2.metrics["deviation"]),
                  "fell": zero(s2.metrics["fell"]), "blown_up": s2.metrics["blown_up"]}
            if skill:  # the latent that chose this action (the window it produced is scored against it)
                tr["z"] = s.info["z"]
            done = (s2.done > 0) | ~valid
            # fresh episodes where one ended (select_state leaves out the solver internals every step recomputes)
            s3 = select_state(done, pool, s2)
            h3 = where_batch(done, pool_hist, h2)
            return (s3, h3), tr

        (env_state, win), traj = jax.lax.scan(one, (env_state, hist["win"]), jax.random.split(k_act, T))
        hist = dict(hist, win=win)
        if R:  # one window of this rollout per env (a random step) into its ring slot
            rows_ = jnp.arange(nb)
            tau = jax.random.randint(jax.random.fold_in(key, 7), (nb,), 0, T)
            ok = traj["valid"][tau, rows_] > 0
            slot = learner.iteration % R
            replay = hist["replay"]
            new = jnp.where(ok[:, None], traj["amp"][tau, rows_], replay[:, slot])
            hist["replay"] = replay.at[:, slot].set(new)
        return env_state, hist, traj

    def gae(traj, reward):
        return compute_gae(reward, traj["value"], traj["v_next"], traj["done"], traj["trunc"], cfg.gamma, cfg.gae_lambda)

    def minibatch_norm(batch):
        """Valid count and advantage moments of the whole minibatch (all devices' shares)."""
        w = batch["valid"]
        n = jnp.maximum(par.psum(jnp.sum(w)), 1.0)
        adv_mean = par.psum(jnp.sum(w * batch["adv"])) / n
        adv_std = jnp.sqrt(par.psum(jnp.sum(w * (batch["adv"] - adv_mean) ** 2)) / n)
        return n, adv_mean, adv_std

    def ppo_loss(pp, vp, obs_stats, batch, norm):
        """This device's share of the minibatch loss: the shares sum to the full minibatch's loss."""
        n, adv_mean, adv_std = norm
        w = batch["valid"]
        wmean = lambda x: jnp.sum(w * x) / n  # noqa: E731
        obs_n = normalize.normalize(obs_stats, batch["obs"])
        mean, log_std = policy_dist(pp, obs_n)
        logp = _gauss_logp(mean, log_std, batch["action"])
        ratio = jnp.exp(jnp.where(w > 0, logp - batch["logp"], 0.0))
        adv = (batch["adv"] - adv_mean) / (adv_std + 1e-8)
        pg = -wmean(jnp.minimum(ratio * adv, jnp.clip(ratio, 1 - cfg.clip_eps, 1 + cfg.clip_eps) * adv))
        v = value_net.apply(vp, obs_n)[:, 0]
        vl = wmean((v - batch["ret"]) ** 2)
        ent = jnp.sum(log_std + 0.5 * jnp.log(2 * jnp.pi * jnp.e))
        sym = jnp.zeros(())
        if cfg.mirror_weight > 0:
            sym = mirror_loss(lambda o: policy_dist(pp, o)[0], obs_stats, batch["obs"], w, obs_mirror, act_mirror,
                              mean) * jnp.sum(w) / n  # this device's share, like wmean's
        return pg + cfg.value_coef * vl - cfg.entropy_coef * ent / D + cfg.mirror_weight * sym, {
            "policy_loss": pg, "value_loss": vl, "entropy": ent / D,
            "clip_frac": wmean(jnp.abs(ratio - 1) > cfg.clip_eps), "mirror_loss": sym}

    def local_update(learner, traj, k_upd, replay=None):
        """One device: its rollout shard (T, num_envs / D) through GAE and the minibatch epochs."""
        k_upd = par.device_key(k_upd)
        r_style = (amp.style_reward(disc_net, learner.disc, traj["amp"], cfg.disc_loss) if cfg.use_amp
                   else jnp.zeros_like(traj["r_task"]))
        r_style = r_style * traj["valid"]
        w_task, w_amp = reward_weights(cfg, learner.iteration)
        reward = w_task * traj["r_task"] + (w_amp * r_style if cfg.use_amp else 0.0)
        r_enc = jnp.zeros_like(r_style)
        if skill:
            r_enc = amp.encoder_reward(disc_net, learner.disc, traj["amp"], traj["z"]) * traj["valid"]
            reward = reward + cfg.w_enc * r_enc
        adv, ret = gae(traj, reward)
        adv, ret = adv * traj["valid"], ret * traj["valid"]
        keys = ("obs", "action", "logp", "amp", "valid") + (("z",) if skill else ())
        flat = {k: traj[k].reshape((B * T,) + traj[k].shape[2:]) for k in keys}
        flat["adv"], flat["ret"] = adv.reshape(-1), ret.reshape(-1)

        def epoch(carry, k):
            def minibatch(c, idx_k):
                l, = c
                idx, kk = idx_k
                batch = jax.tree_util.tree_map(lambda x: x[idx], flat)
                (loss, pm), (gp, gv) = par.psum(jax.value_and_grad(ppo_loss, argnums=(0, 1), has_aux=True)(
                    l.policy, l.value, l.obs_stats, batch, minibatch_norm(batch)))
                up, op = tx_p.update(gp, l.opt_policy, l.policy)
                if cfg.policy_warmup > 0:  # held: no step, and Adam's moments do not see the warm-up's gradients
                    move = l.iteration >= cfg.policy_warmup
                    up = jax.tree_util.tree_map(lambda u: jnp.where(move, u, jnp.zeros_like(u)), up)
                    op = jax.tree_util.tree_map(lambda new, old: jnp.where(move, new, old), op, l.opt_policy)
                uv, ov = tx_v.update(gv, l.opt_value, l.value)
                l = dataclasses.replace(l, policy=optax.apply_updates(l.policy, up), opt_policy=op,
                                        value=optax.apply_updates(l.value, uv), opt_value=ov)
                if cfg.use_amp and not frozen:
                    e_idx = jax.random.choice(kk, starts, (mb,), p=start_p)
                    e_win = amp.windows(expert_norm, e_idx, W)
                    pol, pol_w = batch["amp"], batch["valid"]
                    if replay is not None:  # part of the policy side from earlier rollouts (this device's rows)
                        flat_rep = replay.reshape(-1, replay.shape[-1])
                        k_r, k_u = jax.random.split(jax.random.fold_in(kk, 3))
                        use = jax.random.uniform(k_u, (mb,)) < cfg.disc_replay_frac
                        old = flat_rep[jax.random.randint(k_r, (mb,), 0, flat_rep.shape[0])]
                        pol, pol_w = jnp.where(use[:, None], old, pol), jnp.where(use, 1.0, pol_w)

                    def d_loss(dp):
                        loss, m = amp.disc_loss(disc_net, dp, e_win, pol, cfg.disc_grad_penalty, policy_weight=pol_w,
                                                kind=cfg.disc_loss)
                        if skill:
                            el = amp.encoder_loss(disc_net, dp, batch["amp"], batch["z"], batch["valid"])
                            loss, m = loss + el, dict(m, enc_loss=el)
                        return loss, m

                    (_, dm), gd = jax.value_and_grad(d_loss, has_aux=True)(l.disc)
                    dm, gd = par.pmean((dm, gd))
                    ud, od = tx_d.update(gd, l.opt_disc, l.disc)
                    l = dataclasses.replace(l, disc=optax.apply_updates(l.disc, ud), opt_disc=od)
                    pm = dict(pm, **dm)
                return (l,), pm

            perm = jax.random.permutation(k, B * T).reshape(n_mb, mb)
            (l,), pm = jax.lax.scan(minibatch, carry, (perm, jax.random.split(jax.random.fold_in(k, 1), n_mb)))
            return (l,), pm

        (learner,), pm = jax.lax.scan(epoch, (learner,), jax.random.split(k_upd, cfg.update_epochs))
        stats = par.update_stats(learner.obs_stats, traj["obs"], mask=traj["valid"])  # all shards' samples
        avg = None if learner.policy_avg is None else jax.tree_util.tree_map(
            lambda a, p: cfg.policy_ema * a + (1.0 - cfg.policy_ema) * p, learner.policy_avg, learner.policy)
        learner = dataclasses.replace(learner, obs_stats=stats, iteration=learner.iteration + 1, policy_avg=avg)
        metrics = {k: jnp.mean(v) for k, v in pm.items()}
        means = par.pmean({"reward": jnp.mean(reward), "task_reward": jnp.mean(traj["r_task"]),
                           "style_reward": jnp.mean(r_style), "deviation": jnp.mean(traj["deviation"]),
                           "enc_reward": jnp.mean(r_enc)})
        sums = par.psum({"fell": jnp.sum(traj["fell"]), "episodes_ended": jnp.sum(traj["done"]),
                         "nonfinite": jnp.sum(1.0 - traj["valid"]), "blown_up": jnp.sum(traj["blown_up"])})
        ended = jnp.maximum(sums["episodes_ended"], 1.0)
        metrics.update(means, fall_rate=sums.pop("fell") / ended, mean_episode_len=B_all * T / ended, **sums)
        return learner, metrics

    rep, rows, steps_rows = par.P(), par.P(par.DATA), par.P(None, par.DATA)
    # with R the replay ring goes in too, each device its own envs' rows
    update = par.data_parallel(local_update, mesh, (rep, steps_rows, rep) + ((rows,) if R else ()), (rep, rep))
    on_mesh = lambda tree, spec: jax.lax.with_sharding_constraint(tree, par.sharding(mesh, spec))  # noqa: E731

    @jax.jit
    def iteration(learner, env_state, hist):
        # The rollout is written for the whole batch and partitioned by XLA (the env batch is split
        # over the devices and the MJX step has no cross-env terms); the update is an explicit
        # per-device program (shard_map) with the cross-device sums written out. shard_map around
        # the MJX step crashes XLA's CPU compiler (jax 0.11.2), automatic partitioning does not.
        key, k_roll, k_upd = jax.random.split(learner.key, 3)
        env_state, hist, traj = rollout(learner, on_mesh(env_state, rows), on_mesh(hist, rows), k_roll)
        extra = (on_mesh(hist["replay"], rows),) if R else ()
        learner, metrics = update(learner, on_mesh(traj, steps_rows), k_upd, *extra)
        learner = dataclasses.replace(learner, key=key)
        return learner, on_mesh(env_state, rows), on_mesh(hist, rows), metrics
    return Trainer(cfg, env, init, init_envs, iteration, policy_net, expert, mesh)


def _library_of(env: PedestrianEnv):
    lib = getattr(env, "library", None)
    if lib is None:
        raise ValueError("the env must keep its MotionLibrary as .library")
    return lib


def policy_apply(policy_net, params, obs_stats, obs):
    """Deterministic action (the Gaussian mean) for executors and evaluation."""
    return policy_net.apply(params["mlp"], normalize.normalize(obs_stats, obs))

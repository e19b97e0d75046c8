"""PULSE's second stage: online distillation of a trained teacher into a Gaussian latent space with a prior.

The method is that of PULSE (Luo et al. 2023, "Universal Humanoid Motion Representations for Physics-Based
Control"): a direct-PD teacher (the motion imitator of imitation.py, or a path follower) is distilled by DAgger
into a variational student

    encoder  E(o)    -> (mu_e, log sigma_e)      o: the env observation, normalised as the teacher does
    prior    P(p)    -> (mu_p, log sigma_p)      p: its first PROPRIO_SIZE entries (proprioception)
    decoder  D(p, z) -> PD action                z ~ N(mu_p + mu_e, sigma_e)   (the residual posterior)

trained on ||D(p, z) - a_teacher(o)||^2 + kl_weight * KL(N(mu_p + mu_e, sigma_e) || N(mu_p, sigma_p)). After it,
the decoder and the prior form a latent action space: a high-level policy outputs a residual r and acts through
D(p, mu_p + r) (`prior_decode`), so whatever it does stays near motions the teacher made.

Online (DAgger): every iteration rolls all envs for `rollout_len` control steps driven by the student (z sampled),
except for the first `teacher_iterations` iterations, driven by the teacher (behaviour cloning start); every sample
is labelled with the teacher's deterministic action on the same observation, so the student learns the teacher's
answer in the states its own mistakes lead to. Envs whose episode ended restart from a pool of fresh resets, as in
ppo.py; non-finite samples are masked out of the loss and counted. One jit-compiled iteration (rollout scan +
`epochs` x `minibatches` Adam steps); `Distiller.train` checkpoints and resumes like ppo.Trainer.train. With
`ema_decay` > 0 the state also keeps an exponential moving average of the weights, and that is what is exported.

The teacher's observation statistics are kept frozen and shipped with the student (`save_student`/`load_student`),
so the student sees exactly the inputs the teacher saw.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import optax

from chatdyn.errors import ChatDynError
from chatdyn.pedestrian import features as Fe
from chatdyn.pedestrian.env import EnvConfig, env_config_from_dict, select_state
from chatdyn.rl import checkpoint, normalize
from chatdyn.rl.loop import run_iterations
from chatdyn.rl.networks import ACTIVATIONS, make_mlp

LOG_SIGMA_RANGE = (-5.0, 2.0)  # std in [0.007, 7.4]: keeps exp() and the KL's 1/sigma^2 finite
METRIC_KEYS = ("action_mse", "kl", "loss")  # non-finite -> DistillError
TEACHER_TASKS = ("imitate", "follow")
FORMAT = "pulse-student"  # meta["format"] of an exported student


@dataclass(frozen=True)
class DistillConfig:
    num_envs: int = 4096
    rollout_len: int = 32
    epochs: int = 4
    minibatches: int = 8
    # 2e-4 beat 5e-4 on the CPU distillation of 2441 (session 30) and ran on the GPU (session 31)
    learning_rate: float = 2e-4
    # PULSE uses 0.01 on a per-joint sum; our action MSE is a per-joint mean, so 0.01 weighs the KL 28x more: on
    # the CPU distillation of 2441 (session 30) the posterior stayed at std 0.95 and the student fell. 5e-4 left a
    # noisy latent (std 0.14) and a student 0.24 m off its paths; 1e-4 (std 0.07) took it to 0.14 m (session 31)
    kl_weight: float = 1e-4
    latent_dim: int = 32
    encoder_hidden: tuple[int, ...] = (512, 256)
    prior_hidden: tuple[int, ...] = (512, 256)
    decoder_hidden: tuple[int, ...] = (1024, 512)
    activation: str = "silu"  # PULSE's networks use SiLU
    # iterations from 0 in which the teacher drives the envs (the labels are always the teacher's)
    teacher_iterations: int = 20
    max_grad_norm: float = 1.0
    # > 0: keep an exponential moving average of the weights (updated once an iteration) and export it: a DAgger
    # student's closed-loop error swings 1.7x between exports 10 iterations apart (session 31) while its training
    # loss stays flat, so one iterate is a lottery ticket. At 0.98 (~50 iterations) the average of two checkpoints
    # followed held-out paths at 0.111 and 0.118 m against their own weights' 0.133 and 0.143 (session 32)
    ema_decay: float = 0.98
    checkpoint_every: int = 50
    seed: int = 0


TINY = DistillConfig(num_envs=4, rollout_len=4, epochs=4, minibatches=2, learning_rate=1e-3, latent_dim=8,
                     encoder_hidden=(32,), prior_hidden=(32,), decoder_hidden=(32,), teacher_iterations=2,
                     checkpoint_every=1, ema_decay=0.0)  # the CLI test runs the average
FULL = DistillConfig()
CONFIGS = {"tiny": TINY, "full": FULL}


class DistillError(ChatDynError):
    """Distillation produced a non-finite loss; nothing was checkpointed from that iteration on."""


def config_from_dict(d: dict) -> DistillConfig:
    """A DistillConfig back from its JSON form (lists -> tuples); unknown keys are ignored."""
    fields = DistillConfig.__dataclass_fields__
    return DistillConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in fields})


def check_config(cfg: DistillConfig) -> None:
    if cfg.num_envs < 1 or cfg.rollout_len < 1 or cfg.epochs < 1 or cfg.minibatches < 1:
        raise ChatDynError("num_envs, rollout_len, epochs and minibatches must be >= 1")
    if (cfg.num_envs * cfg.rollout_len) % cfg.minibatches:
        raise ChatDynError(f"num_envs * rollout_len ({cfg.num_envs * cfg.rollout_len}) must divide into "
                           f"{cfg.minibatches} minibatches")
    if cfg.latent_dim < 1 or cfg.kl_weight < 0 or cfg.teacher_iterations < 0 or cfg.checkpoint_every < 1:
        raise ChatDynError("latent_dim >= 1, kl_weight >= 0, teacher_iterations >= 0 and checkpoint_every >= 1 "
                           f"are required (got {cfg.latent_dim}, {cfg.kl_weight}, {cfg.teacher_iterations}, "
                           f"{cfg.checkpoint_every})")
    if cfg.activation not in ACTIVATIONS:
        raise ChatDynError(f"activation {cfg.activation!r}: expected one of {', '.join(sorted(ACTIVATIONS))}")
    if not 0.0 <= cfg.ema_decay < 1.0:
        raise ChatDynError(f"ema_decay must be in [0, 1) (got {cfg.ema_decay})")


# -- networks and pure functions ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Nets:
    """The student's static shape (hashable: a static argument of jitted callers)."""

    latent_dim: int
    action_size: int
    encoder_hidden: tuple[int, ...]
    prior_hidden: tuple[int, ...]
    decoder_hidden: tuple[int, ...]
    activation: str = "silu"

    @property
    def encoder(self):  # small heads: the posterior starts near N(mu_p, 1), the prior near N(0, 1)
        return make_mlp(self.encoder_hidden, 2 * self.latent_dim, act=self.activation, out_scale=0.1)

    @property
    def prior(self):
        return make_mlp(self.prior_hidden, 2 * self.latent_dim, act=self.activation, out_scale=0.1)

    @property
    def decoder(self):  # as the PPO policies: start near the mean action
        return make_mlp(self.decoder_hidden, self.action_size, act=self.activation, out_scale=0.01)


def nets_of(cfg: DistillConfig, action_size: int) -> Nets:
    return Nets(int(cfg.latent_dim), int(action_size), tuple(cfg.encoder_hidden), tuple(cfg.prior_hidden),
                tuple(cfg.decoder_hidden), cfg.activation)


def init_params(nets: Nets, key: jax.Array, obs_size: int) -> dict:
    ke, kp, kd = jax.random.split(key, 3)
    P = Fe.PROPRIO_SIZE
    return {"encoder": nets.encoder.init(ke, jnp.zeros((1, obs_size))),
            "prior": nets.prior.init(kp, jnp.zeros((1, P))),
            "decoder": nets.decoder.init(kd, jnp.zeros((1, P + nets.latent_dim)))}


def proprio_stats(stats: normalize.RunningStats) -> normalize.RunningStats:
    """The statistics of the observation's proprioceptive part (identity on statistics already that size)."""
    P = Fe.PROPRIO_SIZE
    return normalize.RunningStats(stats.count, stats.mean[..., :P], stats.m2[..., :P])


def gaussian_kl(mu_q, log_sigma_q, mu_p, log_sigma_p) -> jax.Array:
    """KL(N(mu_q, sigma_q) || N(mu_p, sigma_p)) of diagonal Gaussians, summed over the last axis."""
    var_q, var_p = jnp.exp(2 * log_sigma_q), jnp.exp(2 * log_sigma_p)
    return jnp.sum(log_sigma_p - log_sigma_q + (var_q + (mu_q - mu_p) ** 2) / (2 * var_p) - 0.5, axis=-1)


def _split(out: jax.Array) -> tuple[jax.Array, jax.Array]:
    mu, log_sigma = jnp.split(out, 2, axis=-1)
    return mu, jnp.clip(log_sigma, *LOG_SIGMA_RANGE)


def prior_dist(tree, stats, obs, nets: Nets):
    """(mu_p, log sigma_p) and the normalised proprioception of observations (..., O) or (..., PROPRIO_SIZE)."""
    prop_n = normalize.normalize(proprio_stats(stats), obs[..., :Fe.PROPRIO_SIZE])
    mu_p, ls_p = _split(nets.prior.apply(tree["prior"], prop_n))
    return mu_p, ls_p, prop_n


def posterior(tree, stats, obs, nets: Nets):
    """(mean, log sigma) of the posterior N(mu_p + mu_e, sigma_e), the prior's (mu_p, log sigma_p) and the
    normalised proprioception, for full env observations (..., O); `stats` are the teacher's (O,)."""
    mu_p, ls_p, prop_n = prior_dist(tree, stats, obs, nets)
    mu_e, ls_e = _split(nets.encoder.apply(tree["encoder"], normalize.normalize(stats, obs)))
    return mu_p + mu_e, ls_e, mu_p, ls_p, prop_n


def decode(tree, prop_n, z, nets: Nets) -> jax.Array:
    """PD action for normalised proprioception and a latent."""
    return nets.decoder.apply(tree["decoder"], jnp.concatenate([prop_n, z], axis=-1))


def student_action(tree, stats, obs, nets: Nets) -> jax.Array:
    """The deterministic student's PD action for env observations (..., O): z = mu_p + mu_e."""
    mu, _, _, _, prop_n = posterior(tree, stats, obs, nets)
    return decode(tree, prop_n, mu, nets)


def prior_decode(tree, stats, obs, residual, nets: Nets) -> jax.Array:
    """PD action from proprioception and a latent residual on the prior mean: D(p, mu_p + residual), the action
    space of a high-level policy. `obs` may be a full env observation or its proprioception alone."""
    mu_p, _, prop_n = prior_dist(tree, stats, obs, nets)
    return decode(tree, prop_n, mu_p + residual, nets)


def distill_loss(tree, stats, obs, label, weight, key, nets: Nets, kl_weight: float):
    """(loss, metrics) of a batch: the weighted mean over samples of the action MSE (mean over joints) of a
    sampled latent plus kl_weight x the posterior-prior KL (summed over the latent's dimensions)."""
    mu, ls, mu_p, ls_p, prop_n = posterior(tree, stats, obs, nets)
    z = mu + jnp.exp(ls) * jax.random.normal(key, mu.shape)
    mse = jnp.mean((decode(tree, prop_n, z, nets) - label) ** 2, axis=-1)
    kl = gaussian_kl(mu, ls, mu_p, ls_p)
    n = jnp.maximum(jnp.sum(weight), 1.0)
    wmean = lambda x: jnp.sum(weight * x) / n  # noqa: E731
    mse_m, kl_m = wmean(mse), wmean(kl)
    std = wmean(jnp.mean(jnp.exp(ls), -1))
    return mse_m + kl_weight * kl_m, {"action_mse": mse_m, "kl": kl_m, "posterior_std": std}


# -- teacher ------------------------------------------------------------------------------------------------------


def _teacher_task(cfg: dict) -> str:
    task = (cfg or {}).get("task") or "follow"
    if task not in TEACHER_TASKS:
        raise ChatDynError(f"teacher task {task!r}: expected one of {', '.join(TEACHER_TASKS)}")
    return task


def _refuse_hierarchical(where, cfg: dict, low=None) -> None:
    hierarchy = (cfg or {}).get("hierarchy", "direct")
    if low is not None or hierarchy != "direct":
        raise ChatDynError(f"{where}: a hierarchical policy (hierarchy {hierarchy!r}); the teacher must be a "
                           "direct-PD policy (a motion imitator or a path follower)")


def load_teacher(path: str | Path):
    """(executor.Policy, task) of a teacher file: an export (train_pedestrian.py --export) or a training
    checkpoint of a direct-PD run; task "imitate" (a motion imitator) or "follow" (a path follower)."""
    from chatdyn.pedestrian import executor

    path = Path(path)
    header = checkpoint.read_header(path, "policy file")
    if header["checkpoint"]:  # a training checkpoint: its learner, layout rebuilt from its config
        from chatdyn.pedestrian import ppo

        cfg, _ = checkpoint.read_config(path)
        _refuse_hierarchical(path, cfg)
        task = _teacher_task(cfg)
        learner, step, cfg, _ = ppo.restore_checkpoint_file(path)
        return executor.Policy(learner.export_policy, learner.obs_stats, env_config_from_dict(cfg.get("env") or {}),
                               {"config": cfg, "iteration": step}), task
    meta = header["meta"]
    cfg = meta.get("config") or {}
    if meta.get("format") == FORMAT:
        raise ChatDynError(f"{path}: a distilled PULSE student, not a teacher policy")
    _refuse_hierarchical(path, cfg)
    task = _teacher_task(cfg)
    if task == "imitate":
        from chatdyn.pedestrian.imitation import load_imitator

        policy = load_imitator(path)
    else:
        policy = executor.load_policy(path)
    _refuse_hierarchical(path, cfg, policy.low)
    return policy, task


def teacher_env(task: str, env_config: EnvConfig):
    """The env a teacher acts in: the imitation env, or the path-following env."""
    if task == "imitate":
        from chatdyn.pedestrian.imitation import make_imitation_env

        return make_imitation_env(env_config)
    from chatdyn.pedestrian.env import make_env

    return make_env(env_config)


# -- trainer -----------------------------------------------------------------------------------------------------


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class DistillState:
    """Everything that is checkpointed (the teacher comes from its file; the env batch starts afresh)."""

    params: Any  # {"encoder", "prior", "decoder"}
    opt: Any
    key: jax.Array
    iteration: jax.Array
    ema: Any = None  # the weights' moving average when ema_decay > 0 (what is exported), else None (no leaves)


# restores a checkpoint across a change of ema_decay between calls (checkpoint.restore_file)
AVERAGE = ("ema", lambda state: state.params)


def _compact(keypath: str) -> bool:
    """Adam moments are stored as bfloat16 in checkpoints (parameters stay float32)."""
    return keypath.startswith(".opt")


@dataclass(frozen=True)
class Distiller:
    config: DistillConfig
    env: Any
    teacher: Any  # executor.Policy
    teacher_task: str
    teacher_path: str
    nets: Nets
    init: Callable  # key -> DistillState
    init_envs: Callable  # key -> env batch
    step: Callable  # jitted (teacher tree, teacher stats, state, env batch) -> (state, env batch, metrics)

    def iteration(self, state: DistillState, env_state):
        """One DAgger iteration: (state, env batch, metrics)."""
        return self.step(self.teacher.params, self.teacher.obs_stats, state, env_state)

    def save(self, ckpt_dir: str, state: DistillState, keep: int = 2) -> None:
        cfg = self.config
        checkpoint.save(ckpt_dir, int(state.iteration), state, config=cfg, keep=keep, compact=_compact,
                        extra={"teacher": self.teacher_path, "teacher_task": self.teacher_task,
                               "obs_size": int(self.env.obs_size), "action_size": int(self.env.action_size),
                               "env_steps": int(state.iteration) * cfg.num_envs * cfg.rollout_len})

    def restore(self, ckpt_dir: str, step: int | None = None) -> DistillState:
        state, _, _, _ = checkpoint.restore(ckpt_dir, self.init(jax.random.PRNGKey(0)), step, optional=AVERAGE)
        return jax.tree_util.tree_map(jnp.asarray, state)

    def from_student(self, path: str | Path) -> DistillState:
        """A fresh state (new Adam moments, the file's iteration) whose weights are an exported student's: to go
        on distilling from an export whose checkpoint was not kept. The student must have this run's shape."""
        s = load_student(path)
        if s.nets != self.nets or s.obs_size != int(self.env.obs_size):
            raise ChatDynError(f"{path}: a student of shape {s.nets} over {s.obs_size} observations; this run "
                               f"distils into {self.nets} over {int(self.env.obs_size)}")
        params = jax.tree_util.tree_map(jnp.asarray, s.params)
        state = self.init(jax.random.PRNGKey(self.config.seed))
        return dataclasses.replace(state, params=params, opt=_optimizer(self.config).init(params),
                                   iteration=jnp.asarray(int(s.meta.get("iteration", 0)), jnp.int32),
                                   ema=params if state.ema is not None else None)

    def train(self, key: jax.Array | None = None, ckpt_dir: str | None = None, minutes: float | None = None,
              iterations: int | None = None, log: Callable[[dict], None] | None = None, keep: int = 2,
              init_student: str | Path | None = None):
        """Run iterations (for `minutes` of wall clock, compile included, or `iterations`), resuming from the
        newest checkpoint in ckpt_dir (else from `init_student`'s weights, if given, else from scratch) and
        checkpointing every `checkpoint_every` and at the end. Returns (state, per-iteration metrics)."""
        cfg = self.config
        key = jax.random.PRNGKey(cfg.seed) if key is None else key
        state = self.init(key)
        if ckpt_dir and checkpoint.latest_step(ckpt_dir) is not None:
            state = self.restore(ckpt_dir)
        elif init_student is not None:
            state = self.from_student(init_student)
        env_state = self.init_envs(jax.random.fold_in(state.key, int(state.iteration)))

        def step(carry):
            state, env_state, metrics = self.iteration(*carry)
            return (state, env_state), metrics

        save = (lambda c: self.save(ckpt_dir, c[0], keep)) if ckpt_dir else None
        (state, _), history = run_iterations(
            step, (state, env_state), iteration_of=lambda c: c[0].iteration, save=save, every=cfg.checkpoint_every,
            finite_keys=METRIC_KEYS, error=DistillError, minutes=minutes, iterations=iterations, log=log,
            where=ckpt_dir)
        return state, history

    def export(self, path: str | Path, state: DistillState, command: str = "") -> Path:
        """The student file of a state: its moving average of the weights when it keeps one, else its weights."""
        params = state.params if state.ema is None else state.ema
        return save_student(path, params, self.teacher.obs_stats, self.config, self.teacher.env_config,
                            teacher=self.teacher_path, teacher_task=self.teacher_task,
                            iteration=int(state.iteration), command=command)


def _optimizer(cfg: DistillConfig):
    return optax.chain(optax.clip_by_global_norm(cfg.max_grad_norm), optax.adam(cfg.learning_rate))


def _init_state(nets: Nets, tx, key: jax.Array, obs_size: int, ema: bool = False) -> DistillState:
    k_p, k_s = jax.random.split(key)
    params = init_params(nets, k_p, obs_size)
    return DistillState(params, tx.init(params), k_s, jnp.zeros((), jnp.int32), params if ema else None)


def _restore_file(path: Path, template: DistillState) -> tuple[DistillState, int, dict, dict]:
    """checkpoint.restore_file, also across a change of ema_decay between calls: a checkpoint without a moving
    average starts one at its weights, and one with it restored by a run without it drops it."""
    state, step, config, extra = checkpoint.restore_file(path, template, optional=AVERAGE)
    return jax.tree_util.tree_map(jnp.asarray, state), step, config, extra


def _check_teacher(policy, env) -> None:
    from chatdyn.pedestrian.executor import mlp_io

    n_in, n_out = mlp_io(policy.params["mlp"])
    if n_in != env.obs_size or n_out != env.action_size:
        raise ChatDynError(f"the teacher maps {n_in} -> {n_out}, its env {env.obs_size} -> {env.action_size}")
    if tuple(policy.obs_stats.mean.shape) != (env.obs_size,):
        raise ChatDynError(f"the teacher's observation statistics have shape {tuple(policy.obs_stats.mean.shape)}, "
                           f"its env observes {env.obs_size} values")
    if env.obs_size < Fe.PROPRIO_SIZE:
        raise ChatDynError(f"the env observes {env.obs_size} values, fewer than the proprioception's "
                           f"{Fe.PROPRIO_SIZE}")


def make_distill(config: DistillConfig = FULL, teacher=None, env=None) -> Distiller:
    """The Distiller of a teacher: an executor.Policy (direct PD; its meta["config"]["task"] picks the env) or a
    teacher file (load_teacher). `env` (the teacher's kind of env) replaces the one built from the teacher's
    env config (tests: a small library)."""
    from chatdyn.pedestrian.executor import Policy, make_actor

    cfg = config
    check_config(cfg)
    if teacher is None:
        raise ChatDynError("make_distill needs a teacher (an executor.Policy or a teacher file)")
    teacher_path = ""
    if isinstance(teacher, (str, Path)):
        teacher_path = str(teacher)
        teacher, task = load_teacher(teacher)
    elif isinstance(teacher, Policy):
        _refuse_hierarchical("teacher", (teacher.meta or {}).get("config"), teacher.low)
        task = _teacher_task((teacher.meta or {}).get("config"))
        teacher_path = str((teacher.meta or {}).get("path", ""))
    else:
        raise ChatDynError(f"teacher: expected an executor.Policy or a file, got {type(teacher).__name__}")
    as_jnp = partial(jax.tree_util.tree_map, jnp.asarray)
    teacher = dataclasses.replace(teacher, params=as_jnp(teacher.params),
                                  obs_stats=as_jnp(normalize.from_stored(teacher.obs_stats)))
    env = env if env is not None else teacher_env(task, teacher.env_config)
    _check_teacher(teacher, env)
    B, T, n_mb = cfg.num_envs, cfg.rollout_len, cfg.minibatches
    mb = B * T // n_mb
    nets = nets_of(cfg, env.action_size)
    teacher_act = make_actor(teacher.hidden, env.action_size, None)
    tx = _optimizer(cfg)
    v_reset, v_step = jax.vmap(env.reset), jax.vmap(env.step)
    obs_size = int(env.obs_size)

    def init(key):
        return _init_state(nets, tx, key, obs_size, ema=cfg.ema_decay > 0)

    @jax.jit
    def init_envs(key):
        return v_reset(jax.random.split(key, B))

    def rollout(t_tree, stats, params, env_state, key, by_teacher):
        k_pool, k_act = jax.random.split(key)
        pool = v_reset(jax.random.split(k_pool, B))  # fresh starts for envs that finish in this rollout

        def one(s, k):
            obs = jnp.nan_to_num(s.obs, nan=0.0, posinf=0.0, neginf=0.0)
            # the env clips actions to [-1, 1]: beyond it the teacher's mean says nothing the student must copy
            label = jnp.clip(teacher_act(t_tree, stats, obs), -1.0, 1.0)
            mu, ls, _, _, prop_n = posterior(params, stats, obs, nets)
            a_student = decode(params, prop_n, mu + jnp.exp(ls) * jax.random.normal(k, mu.shape), nets)
            a = jnp.where(by_teacher, label, a_student)
            s2 = v_step(s, a)
            valid = (jnp.all(jnp.isfinite(s.obs), 1) & jnp.all(jnp.isfinite(label), 1) & jnp.all(jnp.isfinite(a), 1)
                     & jnp.all(jnp.isfinite(s2.obs), 1))
            zero = lambda x: jnp.where(valid.reshape((-1,) + (1,) * (x.ndim - 1)), x, 0.0)  # noqa: E731
            tr = {"obs": obs, "label": zero(label), "valid": valid.astype(jnp.float32),
                  "done": jnp.where(valid, s2.done, 1.0), "deviation": zero(s2.metrics["deviation"]),
                  "fell": zero(s2.metrics["fell"])}
            done = (s2.done > 0) | ~valid
            return select_state(done, pool, s2), tr

        return jax.lax.scan(one, env_state, jax.random.split(k_act, T))

    @jax.jit
    def step(t_tree, stats, state, env_state):
        key, k_roll, k_upd = jax.random.split(state.key, 3)
        by_teacher = state.iteration < cfg.teacher_iterations
        env_state, traj = rollout(t_tree, stats, state.params, env_state, k_roll, by_teacher)
        flat = {k: traj[k].reshape((B * T,) + traj[k].shape[2:]) for k in ("obs", "label", "valid")}
        # the deterministic student on the states just visited, before it learns from them (DAgger's test error)
        a_det = student_action(state.params, stats, flat["obs"], nets)
        n_valid = jnp.maximum(jnp.sum(flat["valid"]), 1.0)
        fresh_mse = jnp.sum(flat["valid"] * jnp.mean((a_det - flat["label"]) ** 2, -1)) / n_valid
        loss_fn = partial(distill_loss, nets=nets, kl_weight=cfg.kl_weight)

        def epoch(carry, k):
            def minibatch(c, idx_k):
                params, opt = c
                idx, kk = idx_k
                b = jax.tree_util.tree_map(lambda x: x[idx], flat)
                (loss, m), g = jax.value_and_grad(loss_fn, has_aux=True)(params, stats, b["obs"], b["label"],
                                                                          b["valid"], kk)
                up, opt = tx.update(g, opt, params)
                return (optax.apply_updates(params, up), opt), dict(m, loss=loss)

            k_perm, k_mb = jax.random.split(k)
            perm = jax.random.permutation(k_perm, B * T).reshape(n_mb, mb)
            return jax.lax.scan(minibatch, carry, (perm, jax.random.split(k_mb, n_mb)))

        (params, opt), pm = jax.lax.scan(epoch, (state.params, state.opt), jax.random.split(k_upd, cfg.epochs))
        metrics = {k: jnp.mean(v) for k, v in pm.items()}
        ended = jnp.sum(traj["done"])
        falls = jnp.sum(traj["fell"])
        metrics.update(fresh_mse=fresh_mse, episodes_ended=ended, mean_episode_len=B * T / jnp.maximum(ended, 1.0),
                       deviation=jnp.sum(traj["deviation"]) / n_valid, fell=falls / n_valid,
                       fall_rate=falls / jnp.maximum(ended, 1.0), nonfinite=jnp.sum(1.0 - traj["valid"]),
                       teacher_driven=by_teacher.astype(jnp.float32))
        ema = None if state.ema is None else jax.tree_util.tree_map(
            lambda e, p: cfg.ema_decay * e + (1.0 - cfg.ema_decay) * p, state.ema, params)
        state = DistillState(params, opt, key, state.iteration + 1, ema)
        return state, env_state, metrics

    return Distiller(cfg, env, teacher, task, teacher_path, nets, init, init_envs, step)


def restore_checkpoint_file(path: str | Path) -> tuple[DistillState, int, dict, dict]:
    """(state, step, config dict, extra) of one distillation checkpoint, its layout rebuilt from its config and
    the widths its extra records (no teacher or env needed: e.g. to export a checkpoint)."""
    cfg_dict, _ = checkpoint.read_config(path)
    cfg = config_from_dict(cfg_dict)
    try:
        extra = checkpoint.read_header(path, "distillation checkpoint")["extra"]
        obs_size, action_size = int(extra["obs_size"]), int(extra["action_size"])
    except Exception:
        raise ChatDynError(f"{path}: not a PULSE distillation checkpoint") from None
    template = _init_state(nets_of(cfg, action_size), _optimizer(cfg), jax.random.PRNGKey(0), obs_size,
                           ema=cfg.ema_decay > 0)
    return _restore_file(Path(path), template)


# -- export --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Student:
    """A distilled student: encoder, prior and decoder parameters, the teacher's observation statistics."""

    params: Any  # {"encoder", "prior", "decoder"}: flax MLP params
    obs_stats: normalize.RunningStats
    latent_dim: int
    encoder_hidden: tuple[int, ...]
    prior_hidden: tuple[int, ...]
    decoder_hidden: tuple[int, ...]
    action_size: int
    activation: str = "silu"
    env_config: EnvConfig = EnvConfig()
    meta: dict = dataclasses.field(default_factory=dict, compare=False)

    @property
    def nets(self) -> Nets:
        return Nets(self.latent_dim, self.action_size, self.encoder_hidden, self.prior_hidden, self.decoder_hidden,
                    self.activation)

    @property
    def obs_size(self) -> int:
        return int(self.obs_stats.mean.shape[0])

    @property
    def teacher_task(self) -> str:
        return self.meta.get("teacher_task", "")

    def tree(self) -> dict:
        return self.params

    # -- as the frozen low level of a hierarchical policy (latent.HighLevelEnv, executor.make_actor) --
    @property
    def key(self) -> tuple:
        """The static shape of the prior + decoder as a low level (latent.low_composer)."""
        return ("pulse", self.nets)

    @property
    def env(self) -> dict:
        """The distillation's EnvConfig fields (latent.check_low_level_env)."""
        return dataclasses.asdict(self.env_config)

    def low_tree(self) -> dict:
        return {"params": self.params, "stats": self.obs_stats}


def student_payload(student: Student) -> tuple[dict, dict]:
    """(arrays, meta) of a student as stored inside a hierarchical export (`student_from` reads them back)."""
    payload = {k: student.params[k] for k in ("encoder", "prior", "decoder")}
    payload["obs_stats"] = normalize.to_stored(student.obs_stats)
    return payload, {k: student.meta[k] for k in ("format", "config", "env", "teacher", "teacher_task", "iteration")
                     if k in student.meta}


def as_policy(student: Student):
    """A path follower's student as a hierarchical path policy (executor.Policy): the encoder's mean head is the
    high level (the residual mu_e on the prior's mean, from the normalised observation), the prior and decoder its
    frozen low level, so D(p, mu_p + mu_e) is `student_action` and the executor runs it as it runs a PPO-trained
    `hierarchy='pulse'` policy; ppo.warm_start_from starts such a run from it."""
    from chatdyn.pedestrian.executor import Policy

    if student.teacher_task != "follow":
        raise ChatDynError(f"a student of a {student.teacher_task or 'unknown'!r} teacher observes no path; only a "
                           "path follower's student runs as a path policy (use it as --low-level of a pulse run)")
    L = student.latent_dim
    layers = student.params["encoder"]["params"]
    head = max(layers, key=lambda n: int(n.split("_")[-1]))
    mean_head = {"kernel": layers[head]["kernel"][:, :L], "bias": layers[head]["bias"][:L]}
    mlp = {"params": dict(layers, **{head: mean_head})}
    meta = dict(student.meta, config={"hierarchy": "pulse", "policy_activation": student.activation,
                                      "latent_dim": L, "env": student.env})
    return Policy({"mlp": mlp}, student.obs_stats, student.env_config, meta, low=student, activation=student.activation)


def save_student(path: str | Path, params, obs_stats, cfg: DistillConfig, env_config: EnvConfig, *,
                 teacher: str = "", teacher_task: str = "", iteration: int = 0, command: str = "") -> Path:
    """A student weight file: {"encoder", "prior", "decoder", "obs_stats"} and what made it."""
    payload = {k: params[k] for k in ("encoder", "prior", "decoder")}
    payload["obs_stats"] = normalize.to_stored(normalize.from_stored(obs_stats))
    env = dataclasses.asdict(env_config) if dataclasses.is_dataclass(env_config) else dict(env_config)
    meta = {"format": FORMAT, "config": dataclasses.asdict(cfg), "teacher": str(teacher), "teacher_task": teacher_task,
            "env": env, "iteration": int(iteration), "command": command}
    return checkpoint.save_params(path, payload, meta=meta)


def load_student(path: str | Path) -> Student:
    """A student weight file written by `save_student` (train/distill_pedestrian.py --export)."""
    path = Path(path)
    if not path.exists():
        raise ChatDynError(f"{path}: no such student file")
    try:
        raw, meta = checkpoint.load_params(path)
    except ChatDynError:
        raise ChatDynError(f"{path}: not a distilled PULSE student (not a weight file)") from None
    return student_from(raw, meta, str(path))


def student_from(raw, meta: dict, path: str) -> Student:
    """A Student from its stored arrays and meta (a student file's, or the "low" entry of a pulse export)."""
    from chatdyn.pedestrian.executor import hidden_sizes, mlp_io

    if meta.get("format") != FORMAT or not isinstance(raw, dict) or not all(
            k in raw for k in ("encoder", "prior", "decoder", "obs_stats")):
        raise ChatDynError(f"{path}: not a distilled PULSE student (train/distill_pedestrian.py --export writes one)")
    try:
        params = {k: jax.tree_util.tree_map(jnp.asarray, raw[k]) for k in ("encoder", "prior", "decoder")}
        stats = normalize.from_stored(raw["obs_stats"])
        (e_in, e_out), (p_in, p_out), (d_in, d_out) = (mlp_io(params[k]) for k in ("encoder", "prior", "decoder"))
        hidden = {k: hidden_sizes(params[k]) for k in params}
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise ChatDynError(f"{path}: a broken PULSE student file ({type(e).__name__}: {e})") from None
    latent = p_out // 2
    P = Fe.PROPRIO_SIZE
    if e_out != 2 * latent or p_in != P or d_in != P + latent or e_in != int(stats.mean.shape[0]) or p_out % 2:
        raise ChatDynError(f"{path}: inconsistent PULSE student (encoder {e_in} -> {e_out}, prior {p_in} -> {p_out}, "
                           f"decoder {d_in} -> {d_out}, {int(stats.mean.shape[0])} observation statistics)")
    cfg = meta.get("config") or {}
    act = cfg.get("activation", "silu")
    if act not in ACTIVATIONS:
        raise ChatDynError(f"{path}: unknown activation {act!r}")
    return Student(params, stats, latent, hidden["encoder"], hidden["prior"], hidden["decoder"], d_out, act,
                   env_config_from_dict(meta.get("env") or {}), meta)


__all__ = ["DistillConfig", "TINY", "FULL", "CONFIGS", "DistillError", "config_from_dict", "Nets", "nets_of",
           "init_params", "proprio_stats", "gaussian_kl", "prior_dist", "posterior", "decode", "student_action",
           "prior_decode", "distill_loss", "load_teacher", "teacher_env", "DistillState", "Distiller", "make_distill",
           "restore_checkpoint_file", "Student", "student_payload", "as_policy", "save_student", "load_student",
           "student_from", "LOG_SIGMA_RANGE"]

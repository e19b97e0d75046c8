"""TD3 for trajectory tracking: twin critics, target policy smoothing, delayed policy updates,
device-resident replay, many envs in parallel; the whole loop is jitted and scanned in chunks.

`make_train(config)` gives `train(key) -> (policy, metrics)`. Underneath, `init(key)` and
`chunk(state, pool)` are pure (so seeds vmap); the Python loop around them only saves checkpoints
(msgpack, no pickle) and honours a wall-clock budget, and resumes from the newest checkpoint.
The "Xu et al." baseline is this trainer with `EnvConfig(history=False, action_mode="direct",
alpha=0)`. Variants that differ only in their env (ablations, Xu et al.) and share one observation
size train together in ONE vmapped program (`make_train(..., envs={name: EnvConfig})`): the same
iterations, updates and seeds for each, at about the device cost of one run.

Data parallel over the devices of a mesh (chatdyn.parallel; all visible devices by default, a mesh
of one on one device): every device steps num_envs / D envs and keeps its own replay shard
(buffer_size / D rows, batch_size / D samples per update); gradients and observation statistics
are averaged across devices, so parameters stay identical everywhere. The state keeps its
single-device layout (env batch and buffer rows along their leading axis, split over the devices),
so checkpoints look the same for any device count; the buffer's `ptr`/`size` count rows of all
shards (D x a shard's), so a buffer checkpoint resumes exactly on the same device count.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import optax

from .. import parallel as par
from ..rl import checkpoint as ckpt
from ..rl import normalize, replay
from ..rl.networks import make_mlp
from . import dynamics as dyn
from . import env as E
from .references import Obstacles, Reference, add_noise, random_obstacles, reference_set


def training_env(**overrides) -> E.EnvConfig:
    """The env TD3 trains in: random initial offsets (uniform scale, so many episodes start near
    the plan as the held-out ones do), planned speeds relative to the own speed, speed error
    weighted like position error (a CPU A/B at equal budget: speed error 0.26 -> 0.08 m/s at equal
    position error against absolute speeds and w_vel 0.2).

    The termination penalty outweighs staying at the largest deviation for ever (5 m at w_pos 1 is
    5 / (1 - gamma) = 167 discounted at gamma 0.97): with -20, a plan beyond grip taught the policy
    to leave the path and end the episode (7 m mean error where the MPC kept 0.5 m)."""
    return E.EnvConfig(**{"reset_noise": 1.0, "reset_noise_uniform": True, "relative_speed": True, "w_vel": 1.0,
                          "termination_penalty": -200.0, **overrides})


@dataclass(frozen=True)
class TD3Config:
    env: E.EnvConfig = field(default_factory=training_env)
    num_envs: int = 512
    horizon: int = 128  # training references are padded to this many frames
    pool_size: int = 4096  # distinct training references (planner interpolation of random keypoints)
    pool_seed: int = 1000
    # share of training references whose speeds ignore bends (beyond grip: the policy learns to
    # run wide and catch up rather than only to follow plans timed the planner's way)
    uncapped_share: float = 0.2
    obstacle_prob: float = 0.3  # share of episodes with obstacles beside the path
    # robustness: each episode adds Gaussian noise of a scale drawn from U(0, plan_noise) m to the
    # planned positions (headings and speeds kept), the perturbation eval/vehicle_eval.py tests
    plan_noise: float = 0.0
    iterations: int = 20000  # vectorised env steps
    chunk: int = 200  # iterations per jitted scan (checkpoints fall between chunks)
    critic_updates: int = 4  # critic updates per iteration (a multiple of policy_delay)
    policy_delay: int = 2
    batch_size: int = 1024
    buffer_size: int = 1_000_000
    warmup: int = 20  # iterations of random actions before learning
    gamma: float = 0.97
    tau: float = 0.005
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    expl_noise: float = 0.1
    policy_noise: float = 0.2
    noise_clip: float = 0.5
    lr_final: float = 0.1  # learning rates decay (cosine) to this fraction by the last iteration
    actor_hidden: tuple = (256, 256, 128, 128, 64, 64)
    critic_hidden: tuple = (1024, 512, 256, 128)
    eval_refs: int = 128  # validation references (seeds disjoint from the held-out ones) for the progress log
    eval_every: int = 5  # chunks between evaluations on them
    # ship the actor of the evaluation with the lowest position + speed error on the validation
    # references instead of the last one: late in training that error still swings by half between
    # evaluations a few thousand updates apart (0.037-0.056 m in the session-7 sweep)
    select_best: bool = False
    # rate (per actor update) of a slow Polyak average of the actor weights. With select_best the
    # average is scored beside the live actor at every evaluation and either may ship: averaging
    # over a few hundred iterations smooths the swings the live actor shows late in training.
    policy_avg: float = 0.0
    ckpt_buffer: bool = True  # include the replay buffer in checkpoints (exact resume)
    ckpt_every: int = 5  # chunks

    def __post_init__(self):
        if self.critic_updates % self.policy_delay:
            raise ValueError("critic_updates must be a multiple of policy_delay")
        if self.iterations % self.chunk:
            raise ValueError("iterations must be a multiple of chunk")


CONFIGS = {
    # a few hundred env steps on CPU: tests only
    "tiny": TD3Config(num_envs=8, horizon=48, pool_size=16, iterations=40, chunk=10, critic_updates=2,
                      batch_size=32, buffer_size=2048, warmup=2, actor_hidden=(32, 32), critic_hidden=(64, 64),
                      eval_refs=8),
    # a laptop run (tens of minutes on 2 cores)
    "cpu": TD3Config(num_envs=64, horizon=100, pool_size=1024, iterations=20000, chunk=200, critic_updates=2,
                     batch_size=256, buffer_size=200_000, actor_hidden=(128, 128, 64, 64),
                     critic_hidden=(256, 256, 128), eval_refs=64),
    # one GPU
    # select_best on 256 validation plans: across the second half of a CPU run their score and the held-out
    # one correlate at 0.995 and pick the held-out best (at 64 plans the choice was no better than the last)
    # policy_avg 0.001 per actor update: an average over about 500 iterations (session 9's run: smoother than the
    # live actor, its best no better than the live actor's best; it costs one more validation rollout per chunk)
    "full": TD3Config(num_envs=1024, batch_size=2048, ckpt_buffer=False, eval_every=1, select_best=True, eval_refs=256,
                      policy_avg=0.001),
}


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class TrainState:
    actor: dict
    critic: dict  # twin critics stacked on a leading axis of 2
    target_actor: dict
    target_critic: dict
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    stats: normalize.RunningStats
    buffer: replay.Replay | None
    env: E.State
    key: jax.Array
    iteration: jax.Array
    variant: jax.Array  # index into the env variants trained side by side (0 when alone)
    # the best evaluated policy so far (config.select_best): {"actor", "stats", "score", "iteration",
    # "averaged" (whether it was the Polyak average)}
    best: dict
    avg_actor: dict  # config.policy_avg's slow average of the actor (the actor itself while off)


def networks(config: TD3Config):
    actor = make_mlp(config.actor_hidden, 2)
    critic = make_mlp(config.critic_hidden, 1)
    return actor, critic


def policy_fn(config_or_hidden, params: dict):
    """Deterministic policy obs -> action in [-1, 1]^2 from {"actor", "stats"} (what ships)."""
    hidden = config_or_hidden.actor_hidden if isinstance(config_or_hidden, TD3Config) else config_or_hidden
    actor = make_mlp(hidden, 2)
    stats = params["stats"]

    def act(obs):
        return jnp.tanh(actor.apply(params["actor"], normalize.normalize(stats, obs)))

    return act


def make_pool(config: TD3Config) -> Reference:
    return reference_set(config.pool_seed, config.pool_size, config.horizon, uncapped_share=config.uncapped_share)


def _sample_episode(config: TD3Config, env_cfg: E.EnvConfig, key, pool: Reference) -> E.State:
    k1, k2, k3, k4 = jax.random.split(key, 4)
    i = jax.random.randint(k1, (), 0, pool.xy.shape[0])
    ref = jax.tree.map(lambda a: a[i], pool)
    if config.plan_noise > 0:
        k_scale, k_xy = jax.random.split(jax.random.fold_in(key, 5))  # the other draws stay as without noise
        ref = add_noise(ref, k_xy, config.plan_noise * jax.random.uniform(k_scale))
    k = config.env.n_obstacles
    obst = random_obstacles(k3, ref, k)
    use = jax.random.uniform(k4) < config.obstacle_prob
    obst = Obstacles(obst.xy, obst.radius, obst.mask & use)
    return E.reset(env_cfg, k2, ref, obst)


def _switch(envs: tuple, fn, variant, *args):
    """fn(env_cfg, *args) for the variant's env; under a vmap over variants every branch runs and
    the right one is selected, which costs little: the env step is cheap next to the networks."""
    if len(envs) == 1:
        return fn(envs[0], *args)
    return jax.lax.switch(variant, [partial(fn, c) for c in envs], *args)


def state_specs(state_axis: int = 0, buffer: bool = True) -> TrainState:
    """PartitionSpecs (a pytree prefix of TrainState): env batch and replay rows split over the
    devices, everything else replicated; `state_axis` 1 when variants are stacked in front."""
    lead = [None] * state_axis
    rows, rep = par.P(*lead, par.DATA), par.P()
    buf = replay.Replay({k: rows for k in ("obs", "action", "reward", "next_obs", "discount")}, rep, rep) \
        if buffer else None
    return TrainState(rep, rep, rep, rep, rep, rep, rep, buf, rows, rep, rep, rep, rep, rep)


def make_fns(config: TD3Config, envs: tuple | None = None, mesh=None):
    """(init(key, pool, variant) -> TrainState, chunk(state, pool) -> (state, metrics),
    evaluate(params, refs, variant)); `envs` (default: config.env alone) are the env variants
    the `variant` index picks from; they must share one observation size.

    `chunk` runs data parallel over `mesh` (chatdyn.parallel.make_mesh: a device count, a list or
    a Mesh; None = all visible devices); its state must be placed with `state_specs` (make_train
    does). `init` builds the whole (global) state; `evaluate` is an ordinary function."""
    envs = (config.env,) if envs is None else tuple(envs)
    mesh = par.make_mesh(mesh)
    n_dev = par.size(mesh)
    n_local = par.check_divisible("num_envs", config.num_envs, mesh)
    batch_local = par.check_divisible("batch_size", config.batch_size, mesh)
    par.check_divisible("buffer_size", config.buffer_size, mesh)
    sizes = {E.obs_size(c) for c in envs}
    if len(sizes) != 1:
        raise ValueError(f"env variants trained together need one observation size, got {sorted(sizes)} "
                         "(set pad_history=True on the variants without history)")
    actor, critic = networks(config)
    obs_dim = sizes.pop()
    n_critic = config.iterations * config.critic_updates
    n_actor = n_critic // config.policy_delay

    def lr(base, steps):
        if config.lr_final >= 1.0:
            return base
        return optax.cosine_decay_schedule(base, max(steps, 1), alpha=config.lr_final)

    actor_tx = optax.adam(lr(config.actor_lr, n_actor))
    critic_tx = optax.chain(optax.clip_by_global_norm(10.0), optax.adam(lr(config.critic_lr, n_critic)))
    n = config.num_envs  # init builds all envs; the mapped functions see n_local of them
    sample_episode = lambda vi, k, pool: _switch(envs, lambda c, k, p: _sample_episode(config, c, k, p), vi, k, pool)
    step_env = lambda vi, s, a: _switch(envs, E.step, vi, s, a)

    def q_values(cparams, obs_n, action):
        x = jnp.concatenate([obs_n, action], axis=-1)
        return jax.vmap(lambda p: critic.apply(p, x)[..., 0])(cparams)  # (2, batch)

    def pi(aparams, obs_n):
        return jnp.tanh(actor.apply(aparams, obs_n))

    def init(key, pool: Reference, variant=0) -> TrainState:
        k_a, k_c, k_e, k_s = jax.random.split(key, 4)
        dummy = jnp.zeros((1, obs_dim))
        aparams = actor.init(k_a, dummy)
        cparams = jax.vmap(lambda k: critic.init(k, jnp.zeros((1, obs_dim + 2))))(jax.random.split(k_c, 2))
        variant = jnp.asarray(variant, jnp.int32)
        env_state = jax.vmap(lambda k: sample_episode(variant, k, pool))(jax.random.split(k_e, n))
        row = {"obs": jnp.zeros(obs_dim), "action": jnp.zeros(2), "reward": jnp.zeros(()),
               "next_obs": jnp.zeros(obs_dim), "discount": jnp.zeros(())}
        stats = normalize.init(obs_dim)
        best = {"actor": aparams, "stats": stats, "score": jnp.full((), jnp.inf), "iteration": jnp.zeros((), jnp.int32),
                "averaged": jnp.zeros((), bool)}
        return TrainState(aparams, cparams, aparams, cparams, actor_tx.init(aparams), critic_tx.init(cparams),
                          stats, replay.init(config.buffer_size, row), env_state, k_s,
                          jnp.zeros((), jnp.int32), variant, best, aparams)

    def env_step(ts: TrainState, key, pool):
        k_noise, k_rand, k_reset = jax.random.split(key, 3)
        obs = ts.env.obs
        act = pi(ts.actor, normalize.normalize(ts.stats, obs))
        act = jnp.clip(act + config.expl_noise * jax.random.normal(k_noise, act.shape), -1.0, 1.0)
        random_act = jax.random.uniform(k_rand, act.shape, minval=-1.0, maxval=1.0)
        act = jnp.where(ts.iteration < config.warmup, random_act, act)
        nxt = jax.vmap(lambda s, a: step_env(ts.variant, s, a))(ts.env, act)
        discount = 1.0 - nxt.done * (1.0 - nxt.info["truncated"])
        batch = {"obs": obs, "action": act, "reward": nxt.reward, "next_obs": nxt.obs, "discount": discount}
        fresh = jax.vmap(lambda k: sample_episode(ts.variant, k, pool))(jax.random.split(k_reset, n_local))
        done = nxt.done > 0
        env_state = jax.tree.map(lambda a, b: jnp.where(done.reshape((-1,) + (1,) * (a.ndim - 1)), a, b), fresh, nxt)
        stats = par.update_stats(ts.stats, obs)  # all devices' observations
        buf = replay.insert(ts.buffer, batch)
        m = par.pmean({"reward": jnp.mean(nxt.reward), "pos_err": jnp.mean(nxt.metrics["pos_err"]),
                       "done": jnp.mean(nxt.done)})
        return dataclasses.replace(ts, env=env_state, stats=stats, buffer=buf), m

    def critic_update(ts: TrainState, key):
        b = replay.sample(ts.buffer, key, batch_local)
        obs_n = normalize.normalize(ts.stats, b["obs"])
        nobs_n = normalize.normalize(ts.stats, b["next_obs"])
        noise = jnp.clip(config.policy_noise * jax.random.normal(jax.random.fold_in(key, 1), b["action"].shape),
                         -config.noise_clip, config.noise_clip)
        next_a = jnp.clip(pi(ts.target_actor, nobs_n) + noise, -1.0, 1.0)
        q_next = jnp.min(q_values(ts.target_critic, nobs_n, next_a), axis=0)
        target = jax.lax.stop_gradient(b["reward"] + config.gamma * b["discount"] * q_next)

        def loss(cp):
            q = q_values(cp, obs_n, b["action"])
            return jnp.mean((q - target[None]) ** 2)

        l, g = par.pmean(jax.value_and_grad(loss)(ts.critic))  # the full batch's loss and gradient
        upd, copt = critic_tx.update(g, ts.critic_opt, ts.critic)
        return dataclasses.replace(ts, critic=optax.apply_updates(ts.critic, upd), critic_opt=copt), (l, obs_n)

    def actor_update(ts: TrainState, obs_n):
        def loss(ap):
            a = pi(ap, obs_n)
            q1 = jax.vmap(lambda p: critic.apply(p, jnp.concatenate([obs_n, a], -1))[..., 0])(ts.critic)[0]
            return -jnp.mean(q1)

        l, g = par.pmean(jax.value_and_grad(loss)(ts.actor))
        upd, aopt = actor_tx.update(g, ts.actor_opt, ts.actor)
        aparams = optax.apply_updates(ts.actor, upd)
        soft = lambda t, s, rate=config.tau: jax.tree.map(lambda x, y: (1 - rate) * x + rate * y, t, s)
        avg = soft(ts.avg_actor, aparams, config.policy_avg) if config.policy_avg > 0 else aparams
        return dataclasses.replace(ts, actor=aparams, actor_opt=aopt, target_actor=soft(ts.target_actor, aparams),
                                   target_critic=soft(ts.target_critic, ts.critic), avg_actor=avg), l

    def learn(ts: TrainState, key):
        def block(ts, k):
            def one(ts, kk):
                ts, (l, obs_n) = critic_update(ts, kk)
                return ts, (l, obs_n)
            ts, (cl, obs_ns) = jax.lax.scan(one, ts, jax.random.split(k, config.policy_delay))
            ts, al = actor_update(ts, obs_ns[-1])
            return ts, (jnp.mean(cl), al)

        n_blocks = config.critic_updates // config.policy_delay
        learned = ("actor", "critic", "target_actor", "target_critic", "actor_opt", "critic_opt", "avg_actor")

        def run(ts):
            new, (cl, al) = jax.lax.scan(block, ts, jax.random.split(key, n_blocks))
            return {k: getattr(new, k) for k in learned}, jnp.mean(cl), jnp.mean(al)

        def skip(ts):  # warm-up: fill the buffer first
            return {k: getattr(ts, k) for k in learned}, jnp.zeros(()), jnp.zeros(())

        parts, cl, al = jax.lax.cond(ts.iteration >= config.warmup, run, skip, ts)
        return dataclasses.replace(ts, **parts), {"critic_loss": cl, "actor_loss": al}

    def iteration(ts: TrainState, pool):
        key, k_env, k_learn = jax.random.split(ts.key, 3)  # ts.key stays the same on every device
        ts, m_env = env_step(ts, par.device_key(k_env), pool)
        ts, m_learn = learn(ts, par.device_key(k_learn))
        ts = dataclasses.replace(ts, key=key, iteration=ts.iteration + 1)
        return ts, {**m_env, **m_learn}

    def local_buffer(buf: replay.Replay) -> replay.Replay:  # ptr / size in this shard's rows
        return replay.Replay(buf.data, buf.ptr // n_dev, buf.size // n_dev)

    def global_buffer(buf: replay.Replay) -> replay.Replay:
        return replay.Replay(buf.data, buf.ptr * n_dev, buf.size * n_dev)

    def local_chunk(ts: TrainState, pool):
        ts = dataclasses.replace(ts, buffer=local_buffer(ts.buffer))
        ts, ms = jax.lax.scan(lambda s, _: iteration(s, pool), ts, None, length=config.chunk)
        return dataclasses.replace(ts, buffer=global_buffer(ts.buffer)), jax.tree.map(jnp.mean, ms)

    chunk = par.data_parallel(local_chunk, mesh, (state_specs(), par.P()), (state_specs(), par.P()))

    def evaluate(params, refs: Reference, variant=0):
        """Mean position / speed error of the deterministic policy on references (car, no obstacles,
        starting on the plan like the held-out evaluation)."""
        act = policy_fn(config, params)
        start = lambda c, r: E.reset(dataclasses.replace(c, reset_noise=0.0), jax.random.PRNGKey(0), r, None,
                                     jnp.asarray(dyn.CAR))

        def one(ref):
            s0 = _switch(envs, start, variant, ref)

            def body(s, _):
                nxt = step_env(variant, s, act(s.obs))
                return nxt, (nxt.metrics["pos_err"], nxt.metrics["vel_err"])

            _, (pe, ve) = jax.lax.scan(body, s0, None, length=refs.horizon - 1)
            valid = jnp.arange(1, refs.horizon) < ref.length
            return jnp.sum(pe * valid) / jnp.sum(valid), jnp.sum(ve * valid) / jnp.sum(valid)

        pe, ve = jax.vmap(one)(refs)
        return {"eval_pos_err": jnp.mean(pe), "eval_vel_err": jnp.mean(ve)}

    return init, chunk, evaluate


def shipped_params(ts: TrainState, averaged: bool = False) -> dict:
    """The current policy (or, `averaged`, the Polyak average of its actor)."""
    return {"actor": ts.avg_actor if averaged else ts.actor, "stats": ts.stats}


def keep_best(best: dict, actor: dict, stats, score, iteration, averaged=False) -> dict:
    """`best` replaced by the given policy where its validation score is lower."""
    better = score < best["score"]
    new = {"actor": actor, "stats": stats, "score": score, "iteration": iteration,
           "averaged": jnp.asarray(averaged, bool) & jnp.ones_like(better)}
    return jax.tree.map(lambda a, b: jnp.where(better, a, b), new, best)


def final_params(config: TD3Config, current: dict, best: dict) -> dict:
    """What ships: the best evaluated policy under config.select_best (once one was evaluated),
    else the current one (one variant's `shipped_params` and `TrainState.best`)."""
    if config.select_best and bool(jnp.isfinite(best["score"])):
        return {"actor": best["actor"], "stats": best["stats"]}
    return current


def _ckpt_view(config: TD3Config, ts: TrainState) -> TrainState:
    return ts if config.ckpt_buffer else dataclasses.replace(ts, buffer=None)


def make_train(config: TD3Config, ckpt_dir: str | Path | None = None, minutes: float | None = None,
               log=print, eval_every: int | None = None, envs: dict | None = None, devices=None):
    """`train(key) -> (params, metrics)`; resumes from `ckpt_dir`'s newest checkpoint when there is one.

    With `envs` ({name: EnvConfig}), every variant trains side by side in one vmapped program (same
    key, iterations and updates) and `params` is {name: params}; metrics carry a leading variant axis
    in "state" and one history row per chunk with per-variant values under "<name>/<metric>".

    `devices`: how many (or which) devices train data parallel; None = all visible. `eval_every`
    (chunks; default config.eval_every, 0 = never) sets how often the validation references are run;
    with config.select_best the best of those evaluations ships, and metrics carry "selected"
    ({"iteration", "score"}, per variant under its name)."""
    names = list(envs) if envs else None
    eval_every = config.eval_every if eval_every is None else eval_every
    mesh = par.make_mesh(devices)
    init, chunk, evaluate = make_fns(config, tuple(envs.values()) if envs else None, mesh)
    pool = make_pool(config)
    eval_refs = reference_set(config.pool_seed + 7919, config.eval_refs, config.horizon)
    n_chunks = config.iterations // config.chunk
    specs = state_specs(1 if names else 0)
    shardings = jax.tree.map(lambda s: par.sharding(mesh, s), specs, is_leaf=lambda x: isinstance(x, par.P))
    place = lambda ts: par.place(ts, mesh, specs)  # env batch and replay rows over the devices
    if names:
        variants = jnp.arange(len(names), dtype=jnp.int32)
        init_all = jax.jit(lambda key, pool: jax.vmap(lambda v: init(key, pool, v))(variants), out_shardings=shardings)
        chunk_j = jax.jit(jax.vmap(chunk, in_axes=(0, None)), donate_argnums=0)
        eval_j = jax.jit(jax.vmap(evaluate, in_axes=(0, None, 0)))
        evaluate_all = lambda ts, avg=False: eval_j(shipped_params(ts, avg), eval_refs, ts.variant)
        keep_j = jax.jit(jax.vmap(keep_best, in_axes=(0, 0, 0, 0, 0, None)), static_argnums=5)
    else:
        init_all = jax.jit(init, out_shardings=shardings)
        chunk_j = jax.jit(chunk, donate_argnums=0)
        eval_j = jax.jit(evaluate)
        evaluate_all = lambda ts, avg=False: eval_j(shipped_params(ts, avg), eval_refs)
        keep_j = jax.jit(keep_best, static_argnums=5)

    def row(m: dict) -> dict:
        if not names:
            return {k: float(v) for k, v in m.items()}
        return {f"{name}/{k}": float(v[i]) for k, v in m.items() for i, name in enumerate(names)}

    def train(key):
        t0 = time.time()
        ts = init_all(key, pool)
        start = 0
        if ckpt_dir is not None and ckpt.latest_step(ckpt_dir) is not None:
            ts = par.to_host(ts)  # the template; restore fills it in
            restored, step, _, _ = ckpt.restore(ckpt_dir, _ckpt_view(config, ts))
            ts = restored if config.ckpt_buffer else dataclasses.replace(restored, buffer=ts.buffer)
            ts = jax.tree.map(jnp.asarray, ts)
            if not config.ckpt_buffer:  # an empty buffer: explore again briefly before learning
                ts = dataclasses.replace(ts, iteration=jnp.full_like(ts.iteration, step))
            start = step // config.chunk
            log(f"resumed from {ckpt_dir} at iteration {step}")
            ts = place(ts)
        history = []
        for c in range(start, n_chunks):
            ts, m = chunk_j(ts, pool)
            m = row(m)
            it = (c + 1) * config.chunk
            m.update(iteration=it, env_steps=it * config.num_envs, wall_s=round(time.time() - t0, 2))
            if eval_every and ((c + 1) % eval_every == 0 or c + 1 == n_chunks):
                ev = evaluate_all(ts)
                m.update(row(ev))
                if config.policy_avg > 0:
                    ev_avg = evaluate_all(ts, True)
                    m.update(row({f"avg_{k}": v for k, v in ev_avg.items()}))
                if config.select_best:  # only the policy's few arrays pass through: no copy of the buffer
                    score = ev["eval_pos_err"] + ev["eval_vel_err"]
                    best = keep_j(ts.best, ts.actor, ts.stats, score, ts.iteration, False)
                    if config.policy_avg > 0:
                        score = ev_avg["eval_pos_err"] + ev_avg["eval_vel_err"]
                        best = keep_j(best, ts.avg_actor, ts.stats, score, ts.iteration, True)
                    ts = dataclasses.replace(ts, best=best)
            history.append(m)
            log(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in m.items()))
            out_of_time = minutes is not None and time.time() - t0 > 60 * minutes
            if ckpt_dir is not None and ((c + 1) % config.ckpt_every == 0 or c + 1 == n_chunks or out_of_time):
                host = par.to_host(_ckpt_view(config, ts))  # every process joins the gather
                if jax.process_index() == 0:
                    ckpt.save(ckpt_dir, it, host, config, keep=2)
            if out_of_time:
                log(f"stopping after {minutes} min at iteration {it}")
                break
        iteration = int(jnp.max(ts.iteration))
        current, best = shipped_params(ts), ts.best
        chosen = lambda b: {"iteration": int(b["iteration"]), "score": float(b["score"]),
                            "averaged": bool(b["averaged"])}
        out = {"history": history, "iteration": iteration, "state": ts}
        if not names:
            if config.select_best:
                out["selected"] = chosen(best)
            return final_params(config, current, best), out
        part = lambda tree, i: jax.tree.map(lambda a: a[i], tree)
        params = {n: final_params(config, part(current, i), part(best, i)) for i, n in enumerate(names)}
        if config.select_best:
            out["selected"] = {n: chosen(part(best, i)) for i, n in enumerate(names)}
        return params, out

    return train


def config_from_dict(d: dict) -> TD3Config:
    """Rebuild a TD3Config from its JSON form (weight sidecars and checkpoints store it)."""
    d = dict(d)
    env = dict(d.pop("env", {}))
    limits = dyn.Limits(**env.pop("limits", {}))
    fields = {f.name for f in dataclasses.fields(TD3Config)}
    d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items() if k in fields}
    return TD3Config(env=E.EnvConfig(limits=limits, **env), **d)

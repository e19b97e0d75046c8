"""Hierarchical control through a latent skill space: wrappers, encoder objective, and the two-stage
train -> export -> execute path on the real MJX env (tiny sizes)."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from chatdyn.errors import ChatDynError
from chatdyn.map import data_dir
from chatdyn.pedestrian import amp, latent
from chatdyn.pedestrian import features as Fe
from chatdyn.pedestrian.env import State
from chatdyn.rl import normalize
from chatdyn.rl.networks import make_mlp

needs_data = pytest.mark.skipif(not (data_dir() / "motions").exists(), reason="shared motion data not present")
NJ = 28


@dataclasses.dataclass(frozen=True)
class _Cfg:
    max_deviation: float = 2.0


class FakeBase:
    """Stands in for PedestrianEnv: obs = [t, t, ...] (proprio) + 3 path numbers; records the last action."""

    obs_size = Fe.PROPRIO_SIZE + 3
    action_size = NJ
    library = None
    cfg = _Cfg()

    def reset(self, key, path=None):
        info = {"t": jnp.zeros((), jnp.int32), "key": key, "last_action": jnp.zeros(NJ)}
        return State(jnp.zeros(1), jnp.zeros(self.obs_size), jnp.ones(()), jnp.zeros(()), {}, info)

    def step(self, state, action):
        t = state.info["t"] + 1
        obs = jnp.full(self.obs_size, t, jnp.float32)
        info = dict(state.info, t=t, last_action=action)
        return State(state.pipeline_state, obs, jnp.ones(()), jnp.zeros(()), {}, info)


def test_skill_env_holds_unit_latents_for_the_configured_steps():
    env = latent.SkillEnv(FakeBase(), latent_dim=8, z_steps=(3, 5))
    s0 = env.reset(jax.random.PRNGKey(0))
    assert env.obs_size == Fe.PROPRIO_SIZE + 8 and s0.obs.shape == (env.obs_size,)

    def one(s, _):
        s = env.step(s, jnp.zeros(NJ))
        return s, (s.info["z"], s.obs, s.reward)

    _, (zs, obs, rew) = jax.jit(lambda s: jax.lax.scan(one, s, None, length=60))(s0)
    zs, obs = np.asarray(zs), np.asarray(obs)
    np.testing.assert_allclose(np.linalg.norm(zs, axis=1), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(obs[:, Fe.PROPRIO_SIZE:], zs)  # the latent is what the policy sees
    np.testing.assert_array_equal(obs[:, 0], np.arange(1, 61))  # proprioception passes through
    assert float(np.abs(np.asarray(rew)).max()) == 0.0  # no path task while pretraining skills
    changes = np.flatnonzero(np.any(np.diff(zs, axis=0) != 0, axis=1)) + 1
    holds = np.diff(changes)
    assert len(changes) >= 10 and holds.min() >= 3 and holds.max() <= 5, holds
    with pytest.raises(ChatDynError, match="z_steps"):
        latent.SkillEnv(FakeBase(), 8, (5, 3))


def test_high_level_env_acts_through_the_frozen_low_level():
    low_net = make_mlp((16,), NJ, act="relu", out_scale=1.0)
    params = {"mlp": low_net.init(jax.random.PRNGKey(1), jnp.zeros((1, Fe.PROPRIO_SIZE + 4))),
              "log_std": jnp.zeros(NJ)}
    stats = normalize.init(Fe.PROPRIO_SIZE + 4)
    low = latent.LowLevel(params, stats, (16,), 4, NJ)
    # out_scale differs from the executor's 0.01: the composition must use the file's own weights only
    env = latent.HighLevelEnv(FakeBase(), low)
    assert env.action_size == 4 and env.obs_size == FakeBase.obs_size
    s = env.step(env.step(env.reset(jax.random.PRNGKey(0)), jnp.ones(4)), jnp.array([3.0, 0, 0, 0]))
    want = low.net().apply(params["mlp"], normalize.normalize(
        stats, jnp.concatenate([jnp.full(Fe.PROPRIO_SIZE, 1.0), jnp.array([1.0, 0, 0, 0])])))
    np.testing.assert_allclose(np.asarray(s.info["last_action"]), np.asarray(want), rtol=1e-5, atol=1e-6)
    with pytest.raises(ChatDynError, match="joints"):
        latent.HighLevelEnv(FakeBase(), dataclasses.replace(low, action_size=12))


def test_high_level_refuses_an_env_unlike_its_low_levels_skill_run():
    from chatdyn.pedestrian.env import EnvConfig

    params = {"mlp": make_mlp((16,), NJ).init(jax.random.PRNGKey(0), jnp.zeros((1, Fe.PROPRIO_SIZE + 4)))}
    stats = normalize.init(Fe.PROPRIO_SIZE + 4)
    trained = dataclasses.asdict(EnvConfig(pd_offset="pose", solver="cg", solver_iterations=3))
    low = latent.LowLevel(params, stats, (16,), 4, NJ, env=trained)
    latent.check_low_level_env(low, EnvConfig(pd_offset="pose", solver="cg", solver_iterations=3), "low.msgpack")
    with pytest.raises(ChatDynError) as e:
        latent.check_low_level_env(low, EnvConfig(), "low.msgpack")
    msg = str(e.value)
    assert "pd_offset='pose'" in msg and "solver='cg'" in msg and "solver_iterations=3" in msg
    assert "--env pd_offset=pose --env solver=cg --env solver_iterations=3" in msg and "timestep" not in msg
    # fields that do not change what a latent does (the path task's) may differ
    latent.check_low_level_env(low, EnvConfig(pd_offset="pose", solver="cg", solver_iterations=3, max_deviation=9.0), "x")
    # a file from before the env was recorded is taken as it is
    latent.check_low_level_env(dataclasses.replace(low, env=None), EnvConfig(), "old.msgpack")


def test_encoder_objective_rewards_revealed_latents_and_learns():
    disc = amp.make_discriminator((32,), outputs=1 + 3)
    x = jax.random.normal(jax.random.PRNGKey(0), (64, 10))
    z = jax.vmap(lambda k: latent.sample_z(k, 3))(jax.random.split(jax.random.PRNGKey(1), 64))
    params = disc.init(jax.random.PRNGKey(2), x)
    r = amp.encoder_reward(disc, params, x, z)
    assert r.shape == (64,) and float(r.min()) >= 0.0 and float(r.max()) <= 1.0 + 1e-6
    w = jnp.ones(64)
    loss0 = float(amp.encoder_loss(disc, params, x, z, w))
    g = jax.jit(jax.grad(lambda p: amp.encoder_loss(disc, p, x, z, w)))
    for _ in range(200):
        params = jax.tree_util.tree_map(lambda p, d: p - 0.05 * d, params, g(params))
    loss1 = float(amp.encoder_loss(disc, params, x, z, w))
    assert loss1 < loss0 - 0.3 and loss1 < -0.5, (loss0, loss1)
    # the AMP logit regulariser sees only the logit column, not the encoder head
    _, m = amp.disc_loss(disc, params, x[:32], x[32:])
    assert np.isfinite(float(m["disc_loss"]))
    assert float(latent.unit(jnp.zeros(3))[0]) == 1.0  # a zero raw latent still maps onto the sphere


@pytest.mark.slow
@needs_data
def test_skill_then_high_level_train_export_and_execute(tmp_path, capsys):
    """Both stages through train_pedestrian.py (tiny), then the executor runs the high-level export."""
    import importlib.util
    from pathlib import Path

    from chatdyn.pedestrian import executor

    spec = importlib.util.spec_from_file_location("train_pedestrian", Path(__file__).parents[1] / "train" / "train_pedestrian.py")
    tp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tp)
    low_file, high_file = tmp_path / "low.msgpack", tmp_path / "policy.msgpack"
    assert tp.main(["--config", "tiny", "--hierarchy", "skill", "--latent-dim", "4", "--ckpt", str(tmp_path / "ck_low"),
                    "--iterations", "2", "--log", str(tmp_path / "low.jsonl"), "--export", str(low_file)]) == 0
    rows = [json.loads(line) for line in (tmp_path / "low.jsonl").read_text().splitlines()]
    assert len(rows) == 2 and all(np.isfinite(r["enc_loss"]) and r["enc_reward"] >= 0 for r in rows)
    assert rows[-1]["task_reward"] == 0.0  # the skill stage has no path task
    with pytest.raises(ChatDynError, match="low-level skill controller"):
        executor.load_policy(low_file)

    assert latent.load_low_level(low_file).env["pd_offset"] == "range"  # the skill run's env rides in its export
    with pytest.raises(SystemExit):  # a high level with another action meaning than its low level's
        tp.main(["--config", "tiny", "--hierarchy", "high", "--low-level", str(low_file), "--latent-dim", "4",
                 "--env", "pd_offset=pose", "--ckpt", str(tmp_path / "ck_bad"), "--iterations", "1"])
    assert latent.load_low_level(low_file).disc_loss == "lsgan"
    capsys.readouterr()
    with pytest.raises(SystemExit):  # its frozen critic scores with its own loss's reward
        tp.main(["--config", "tiny", "--hierarchy", "high", "--low-level", str(low_file), "--latent-dim", "4",
                 "--set", "disc_loss=logistic", "--ckpt", str(tmp_path / "ck_bad"), "--iterations", "1"])
    assert "trained with disc_loss 'lsgan'" in capsys.readouterr().err
    assert tp.main(["--config", "tiny", "--hierarchy", "high", "--low-level", str(low_file), "--latent-dim", "4",
                    "--ckpt", str(tmp_path / "ck_high"), "--iterations", "1", "--export", str(high_file)]) == 0
    # the high level is scored by the skill stage's discriminator and leaves it untouched
    from chatdyn.pedestrian import ppo
    from chatdyn.rl import checkpoint

    low = latent.load_low_level(low_file)
    assert low.disc is not None
    ck = tmp_path / "ck_high"
    learner, _, _, _ = ppo.restore_checkpoint_file(ck / f"ckpt_{checkpoint.latest_step(ck):09d}.msgpack")
    for a, b in zip(jax.tree.leaves(learner.disc), jax.tree.leaves(low.disc)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    policy = executor.load_policy(high_file)
    assert policy.low is not None and policy.low_key == ("ase", policy.low.hidden, 4, NJ)
    path = np.stack([np.linspace(0, 1.5, 40), np.zeros(40)], 1)
    # no run-up (lead=0): both simulators start from the same state
    rec = executor.rollout(policy, [path], jax.random.PRNGKey(0), backend="native", lead=0)
    assert rec["xpos"].shape[2:] == (15, 3) and np.isfinite(rec["xpos"]).all()
    mjx_rec = executor.rollout(policy, [path], jax.random.PRNGKey(0), backend="mjx", lead=0)  # batched MJX
    assert np.isfinite(mjx_rec["xpos"]).all()
    # same start and control law; the two simulators agree closely over the first steps (see native.py)
    np.testing.assert_allclose(mjx_rec["xpos"][0, :3, 0], rec["xpos"][0, :3, 0], atol=2e-3)
    # the high level drives the body: a different latent policy (perturbed weights) moves it differently
    other = dataclasses.replace(policy, params=jax.tree_util.tree_map(lambda p: p * 0.0, policy.params))
    rec2 = executor.rollout(other, [path], jax.random.PRNGKey(0), backend="native", lead=0)
    assert float(np.abs(rec2["qpos"][0, 20:] - rec["qpos"][0, 20:]).max()) > 1e-4
    with pytest.raises(SystemExit):
        tp.main(["--config", "tiny", "--hierarchy", "high", "--ckpt", str(tmp_path / "x"), "--iterations", "1"])

"""PULSE's third stage: a task policy over a distilled student's prior and decoder (hierarchy "pulse").

Fast tests build an untrained student file (no distillation run); the slow one trains a tiny pulse high level
through the CLI, warm-started from the student's encoder, exports it and walks it through the executor."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from chatdyn.errors import ChatDynError
from chatdyn.map import data_dir
from chatdyn.pedestrian import executor, latent, ppo, pulse
from chatdyn.pedestrian import humanoid as H
from chatdyn.rl import normalize

ROOT = Path(__file__).resolve().parents[1]
needs_data = pytest.mark.skipif(not (data_dir() / "motions").exists(), reason="shared motion data not present")


def _student_file(path: Path, seed: int = 0, teacher_task: str = "follow", env=ppo.TINY.env) -> Path:
    """An untrained tiny student of a path follower on TINY's env, with non-trivial observation statistics."""
    obs_size = ppo.obs_size_of(env)
    params = pulse.init_params(pulse.nets_of(pulse.TINY, H.NUM_JOINTS), jax.random.PRNGKey(seed), obs_size)
    obs = jax.random.normal(jax.random.PRNGKey(seed + 1), (8, obs_size)) * 1.5 + 0.3
    stats = normalize.update(normalize.init(obs_size), obs)
    return pulse.save_student(path, params, normalize.to_stored(stats), pulse.TINY, env, teacher_task=teacher_task)


def _obs(n: int = 5):
    return jax.random.normal(jax.random.PRNGKey(9), (n, ppo.obs_size_of(ppo.TINY.env)))


def test_a_follower_student_runs_as_a_hierarchical_policy(tmp_path):
    f = _student_file(tmp_path / "s.msgpack")
    s, pol = pulse.load_student(f), executor.load_policy(f)
    assert isinstance(pol.low, pulse.Student) and pol.low_key == s.key and pol.activation == "silu"
    assert pol.hidden == s.encoder_hidden
    act = executor.make_actor(pol.hidden, H.NUM_JOINTS, pol.low_key, pol.activation)
    obs = _obs()
    want = pulse.student_action(s.tree(), s.obs_stats, obs, s.nets)  # D(p, mu_p + mu_e)
    np.testing.assert_allclose(np.asarray(act(pol.tree(), pol.obs_stats, obs)), np.asarray(want), atol=1e-5)
    # the composition of a pulse low level is the prior decode of the high level's residual
    compose, width = latent.low_composer(s.key)
    r = jax.random.normal(jax.random.PRNGKey(4), (obs.shape[0], s.latent_dim))
    assert width == s.latent_dim
    np.testing.assert_allclose(np.asarray(compose(s.low_tree(), obs, r)),
                               np.asarray(pulse.prior_decode(s.params, s.obs_stats, obs, r, s.nets)), atol=1e-6)


def test_an_imitators_student_is_no_path_policy_and_bad_kinds_are_refused(tmp_path):
    f = _student_file(tmp_path / "imit.msgpack", teacher_task="imitate")
    with pytest.raises(ChatDynError, match=r"imit\.msgpack: a student of a 'imitate' teacher observes no path"):
        executor.load_policy(f)
    with pytest.raises(ChatDynError, match="'vae'"):
        latent.low_composer(("vae",))


def test_pulse_configs_check_their_student(tmp_path):
    f = str(_student_file(tmp_path / "s.msgpack"))
    base = dataclasses.replace(ppo.TINY, hierarchy="pulse", low_level=f, latent_dim=pulse.TINY.latent_dim)
    assert ppo.sizes_of(base) == (ppo.obs_size_of(base.env), pulse.TINY.latent_dim)
    with pytest.raises(ChatDynError, match="needs low_level"):
        ppo.make_env_for(dataclasses.replace(base, low_level=""))
    with pytest.raises(ChatDynError, match="latent_dim 8, the config says 16"):
        ppo.make_env_for(dataclasses.replace(base, latent_dim=16))
    other = "pose" if base.env.pd_offset != "pose" else "zero"
    with pytest.raises(ChatDynError, match="pd_offset"):
        ppo.make_env_for(dataclasses.replace(base, env=dataclasses.replace(base.env, pd_offset=other)))
    # warm start: only from a policy over this very student, with the encoder's widths and activation
    pol = executor.load_policy(f)
    with pytest.raises(ChatDynError, match="activation 'silu'"):
        ppo.warm_start_from(pol, dataclasses.replace(base, policy_hidden=pol.hidden))
    good = dataclasses.replace(base, policy_hidden=pol.hidden, policy_activation="silu")
    assert callable(ppo.warm_start_from(pol, good))
    with pytest.raises(ChatDynError, match="layout differs"):
        ppo.warm_start_from(pol, dataclasses.replace(good, policy_hidden=(16,)))
    stranger = executor.load_policy(_student_file(tmp_path / "other.msgpack", seed=5))
    with pytest.raises(ChatDynError, match="does not act through the student"):
        ppo.warm_start_from(stranger, good)


@needs_data
@pytest.mark.slow
def test_cli_trains_a_pulse_high_level_from_the_student_and_the_executor_runs_it(tmp_path):
    sys.path.insert(0, str(ROOT / "train"))
    import train_pedestrian

    f = _student_file(tmp_path / "s.msgpack")
    s = pulse.load_student(f)
    out, ck = tmp_path / "high.msgpack", tmp_path / "ck"
    hidden = ",".join(map(str, s.encoder_hidden))
    assert train_pedestrian.main(["--config", "tiny", "--hierarchy", "pulse", "--low-level", str(f), "--ckpt", str(ck),
                                  "--iterations", "1", "--init-policy", str(f), "--set", f"policy_hidden={hidden}",
                                  "--set", "policy_activation=silu", "--export", str(out)]) == 0
    pol = executor.load_policy(out)
    assert pol.low_key == s.key and pol.activation == "silu" and pol.meta["low_level"]["teacher_task"] == "follow"
    for a, b in zip(jax.tree.leaves(pol.low.params), jax.tree.leaves(s.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # the policy was held (warm-up): its MLP is still the encoder's mean head, read through the run's statistics,
    # and the prior and decoder read the student's own
    act = executor.make_actor(pol.hidden, H.NUM_JOINTS, pol.low_key, pol.activation)
    obs = _obs()
    mu_e = s.nets.encoder.apply(s.params["encoder"], normalize.normalize(pol.obs_stats, obs))[:, :s.latent_dim]
    want = pulse.prior_decode(s.params, s.obs_stats, obs, mu_e, s.nets)
    np.testing.assert_allclose(np.asarray(act(pol.tree(), pol.obs_stats, obs)), np.asarray(want), atol=1e-5)
    # a checkpoint of the run loads as the same hierarchical policy
    ck_pol = executor.load_policy(sorted(ck.glob("*.msgpack"))[-1])
    assert ck_pol.low_key == s.key and ck_pol.activation == "silu"
    # the executor walks it on C MuJoCo and on MJX alike (no run-up, lead=0: both from the same start state)
    path = np.stack([np.linspace(0, 1.5, 40), np.zeros(40)], 1)
    rec = executor.rollout(pol, [path], jax.random.PRNGKey(0), backend="native", lead=0)
    mjx_rec = executor.rollout(pol, [path], jax.random.PRNGKey(0), backend="mjx", lead=0)
    assert np.isfinite(rec["xpos"]).all() and np.isfinite(mjx_rec["xpos"]).all()
    np.testing.assert_allclose(mjx_rec["xpos"][0, :3, 0], rec["xpos"][0, :3, 0], atol=2e-3)
    # the high level drives the body: a zero residual (the prior's mean motion) moves it differently
    still = dataclasses.replace(pol, params=jax.tree_util.tree_map(lambda x: x * 0.0, pol.params))
    rec2 = executor.rollout(still, [path], jax.random.PRNGKey(0), backend="native", lead=0)
    assert float(np.abs(rec2["qpos"][0, 20:] - rec["qpos"][0, 20:]).max()) > 1e-4

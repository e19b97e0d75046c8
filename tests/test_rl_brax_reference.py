"""Our RL pieces against Brax's (the well-kept reference implementations) where both apply."""

import jax.numpy as jnp
import numpy as np
from brax.training.acme import running_statistics, specs
from brax.training.agents.ppo import losses as brax_ppo_losses

from chatdyn.pedestrian.ppo import compute_gae
from chatdyn.rl import normalize


def _rollout(T=12, B=5, seed=0):
    rng = np.random.default_rng(seed)
    reward = rng.normal(size=(T, B)).astype(np.float32)
    value = rng.normal(size=(T + 1, B)).astype(np.float32)  # V(s_0..s_T)
    done = (rng.uniform(size=(T, B)) < 0.15).astype(np.float32)
    return reward, value, done


def test_gae_equals_brax_without_truncation():
    reward, value, done = _rollout()
    # no resets inside the rollout values: v_next of step t is V(s_{t+1}); terminal steps cut the trace
    adv, ret = compute_gae(jnp.asarray(reward), jnp.asarray(value[:-1]), jnp.asarray(value[1:]), jnp.asarray(done),
                           jnp.zeros_like(jnp.asarray(done)), 0.97, 0.9)
    vs, brax_adv = brax_ppo_losses.compute_gae(truncation=jnp.zeros_like(jnp.asarray(done)), termination=jnp.asarray(done),
                                               rewards=jnp.asarray(reward), values=jnp.asarray(value[:-1]),
                                               bootstrap_value=jnp.asarray(value[-1]), lambda_=0.9, discount=0.97)
    np.testing.assert_allclose(ret, vs, rtol=1e-5, atol=1e-5)
    # Brax's advantage is the one-step form r + g V_s(t+1) - V(t); ours is the lambda-return minus V
    one_step = reward + 0.97 * (1 - done) * np.concatenate([np.asarray(vs)[1:], value[-1:]]) - value[:-1]
    np.testing.assert_allclose(brax_adv, one_step, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(adv, np.asarray(ret) - value[:-1], rtol=1e-5, atol=1e-5)


def test_gae_bootstraps_truncated_steps_where_brax_drops_them():
    reward, value, _ = _rollout(T=6, B=3, seed=1)
    done = np.zeros_like(reward)
    done[2, 0] = 1.0  # env 0's episode hits the time limit at step 2
    trunc = done.copy()
    adv, _ = compute_gae(jnp.asarray(reward), jnp.asarray(value[:-1]), jnp.asarray(value[1:]), jnp.asarray(done),
                         jnp.asarray(trunc), 0.99, 0.95)
    _, brax_adv = brax_ppo_losses.compute_gae(truncation=jnp.asarray(trunc), termination=jnp.zeros_like(jnp.asarray(done)),
                                              rewards=jnp.asarray(reward), values=jnp.asarray(value[:-1]),
                                              bootstrap_value=jnp.asarray(value[-1]), lambda_=0.95, discount=0.99)
    assert float(brax_adv[2, 0]) == 0.0  # Brax masks the cut step out of the loss
    np.testing.assert_allclose(adv[2, 0], reward[2, 0] + 0.99 * value[3, 0] - value[2, 0], rtol=1e-5)


def test_running_stats_match_brax_weighted():
    x = np.random.default_rng(2).normal(3.0, 2.0, size=(3, 64, 7)).astype(np.float32)
    w = (np.random.default_rng(3).uniform(size=(3, 64)) < 0.7).astype(np.float32)
    ours = normalize.init(7)
    ref = running_statistics.init_state(specs.Array((7,), jnp.dtype("float32")))
    for b in range(3):
        ours = normalize.update(ours, jnp.asarray(x[b]), jnp.asarray(w[b]))
        ref = running_statistics.update(ref, jnp.asarray(x[b]), weights=jnp.asarray(w[b]))
    assert float(ours.count) == float(w.sum())
    np.testing.assert_allclose(ours.mean, ref.mean, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ours.m2, ref.summed_variance, rtol=1e-4)
    probe = jnp.asarray(x[0, :8])
    np.testing.assert_allclose(normalize.normalize(ours, probe),
                               running_statistics.normalize(probe, ref, max_abs_value=10.0), rtol=1e-4, atol=1e-4)

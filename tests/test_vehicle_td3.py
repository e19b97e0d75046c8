import dataclasses

import jax
import numpy as np
import pytest

from chatdyn.rl import checkpoint as ckpt
from chatdyn.vehicle import td3


@pytest.mark.slow
def test_tiny_train_learns_checkpoints_and_resumes(tmp_path):
    cfg = td3.CONFIGS["tiny"]  # 8 envs x 40 iterations = 320 env steps, 2 critic updates each
    half = dataclasses.replace(cfg, iterations=20)
    init, _, _ = td3.make_fns(cfg)
    p0 = jax.jit(init)(jax.random.PRNGKey(0), td3.make_pool(cfg)).actor

    p_half, out_half = td3.make_train(half, ckpt_dir=tmp_path, log=lambda *_: None)(jax.random.PRNGKey(0))
    assert ckpt.latest_step(tmp_path) == 20
    hist = out_half["history"]
    assert all(np.isfinite(m["critic_loss"]) and np.isfinite(m["actor_loss"]) for m in hist)
    assert hist[-1]["critic_loss"] > 0  # learning happened after the warm-up
    moved = jax.tree.map(lambda a, b: float(np.max(np.abs(np.asarray(a) - np.asarray(b)))), p0, p_half["actor"])
    assert max(jax.tree.leaves(moved)) > 0

    logs = []
    _, out = td3.make_train(cfg, ckpt_dir=tmp_path, log=logs.append)(jax.random.PRNGKey(0))
    assert any("resumed" in l and "20" in l for l in logs)
    assert [m["iteration"] for m in out["history"]] == [30, 40]  # continued, not restarted
    assert out["iteration"] == 40 and ckpt.latest_step(tmp_path) == 40


@pytest.mark.slow
def test_variants_train_side_by_side(tmp_path):
    base = td3.CONFIGS["tiny"]
    cfg = dataclasses.replace(base, iterations=20, select_best=True, eval_every=1, policy_avg=0.3)
    envs = {"ours": cfg.env,
            "xu": dataclasses.replace(cfg.env, history=False, pad_history=True, action_mode="direct", alpha=0.0)}
    params, out = td3.make_train(cfg, log=lambda *_: None, envs=envs)(jax.random.PRNGKey(0))
    assert set(params) == {"ours", "xu"} and out["iteration"] == 20
    assert np.asarray(out["state"].iteration).tolist() == [20, 20]  # the same budget for each
    last = out["history"][-1]
    assert np.isfinite(last["ours/eval_pos_err"]) and np.isfinite(last["xu/eval_pos_err"])
    a, b = (jax.tree.leaves(params[k]["actor"]) for k in ("ours", "xu"))
    assert any(float(np.max(np.abs(np.asarray(x) - np.asarray(y)))) > 0 for x, y in zip(a, b))
    # select_best: each variant ships the actor of its lowest validation score among the evaluations
    # of the live actor and of its Polyak average (policy_avg)
    state = out["state"]
    for k in ("ours", "xu"):
        scores = {(m["iteration"], avg): m[f"{k}/{pre}eval_pos_err"] + m[f"{k}/{pre}eval_vel_err"]
                  for m in out["history"] for avg, pre in ((False, ""), (True, "avg_"))}
        sel = out["selected"][k]
        assert (sel["iteration"], sel["averaged"]) == min(scores, key=scores.get)
        assert sel["score"] == pytest.approx(min(scores.values()), rel=1e-5)
        i = list(params).index(k)
        best = jax.tree.map(lambda a: np.asarray(a[i]), state.best["actor"])
        assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(best), jax.tree.leaves(params[k]["actor"])))
    # the average trails the live actor: different weights, none of them non-finite
    live, avg = jax.tree.leaves(state.actor), jax.tree.leaves(state.avg_actor)
    assert any(float(np.max(np.abs(np.asarray(x) - np.asarray(y)))) > 0 for x, y in zip(live, avg))
    assert all(np.isfinite(np.asarray(x)).all() for x in avg)


def test_keep_best_keeps_the_lower_score():
    best = {"actor": {"w": np.zeros(2)}, "stats": np.zeros(1), "score": np.float32(1.0), "iteration": np.int32(5),
            "averaged": np.bool_(False)}
    worse = td3.keep_best(best, {"w": np.ones(2)}, np.ones(1), np.float32(2.0), np.int32(6))
    assert float(worse["score"]) == 1.0 and int(worse["iteration"]) == 5 and not np.asarray(worse["actor"]["w"]).any()
    better = td3.keep_best(best, {"w": np.ones(2)}, np.ones(1), np.float32(0.5), np.int32(7), True)
    assert float(better["score"]) == 0.5 and int(better["iteration"]) == 7 and np.asarray(better["actor"]["w"]).all()
    assert bool(better["averaged"]) and not bool(worse["averaged"])


def test_variants_must_share_the_observation_size():
    cfg = td3.CONFIGS["tiny"]
    with pytest.raises(ValueError, match="pad_history"):
        td3.make_fns(cfg, (cfg.env, dataclasses.replace(cfg.env, history=False)))


def test_plan_noise_perturbs_only_the_planned_positions():
    cfg = td3.CONFIGS["tiny"]
    pool = td3.make_pool(cfg)
    key = jax.random.PRNGKey(3)
    clean = td3._sample_episode(cfg, cfg.env, key, pool)
    noisy = td3._sample_episode(dataclasses.replace(cfg, plan_noise=0.5), cfg.env, key, pool)
    n = int(clean.ref.length)
    shift = np.linalg.norm(np.asarray(noisy.ref.xy - clean.ref.xy)[:n], axis=-1)
    assert 0 < shift.mean() < 0.5 * 1.26  # at most E|N(0, 0.5^2 I_2)| = 0.63 m (scale drawn from U(0, 0.5))
    np.testing.assert_array_equal(noisy.ref.speed, clean.ref.speed)  # same episode otherwise
    np.testing.assert_array_equal(noisy.ref.heading, clean.ref.heading)
    np.testing.assert_array_equal(noisy.obstacles.mask, clean.obstacles.mask)


def test_sweep_variants_carry_their_own_env_settings():
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("train_vehicle", Path(__file__).parents[1] / "train/train_vehicle.py")
    tv = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tv)
    cfg = tv.build_config("tiny", "no_filter@termination_penalty=-60@tau_future=12")
    assert (cfg.env.alpha, cfg.env.termination_penalty, cfg.env.tau_future) == (0.0, -60.0, 12)
    with pytest.raises(SystemExit, match="no field 'bogus'"):
        tv.build_config("tiny", "ours@bogus=1")
    with pytest.raises(SystemExit, match="must be one of"):
        tv.build_config("tiny", "nope@tau_future=3")

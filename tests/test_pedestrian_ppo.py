"""PPO + AMP: two tiny CPU iterations give finite losses and new params; a second call resumes."""

import dataclasses

import jax
import numpy as np
import pytest

from chatdyn.errors import ChatDynError
from chatdyn.map import data_dir
from chatdyn.pedestrian import amp

pytestmark = pytest.mark.skipif(not (data_dir() / "motions").exists(), reason="shared motion data not present")


@pytest.mark.parametrize("kind", amp.DISC_LOSSES)
def test_disc_loss_prefers_expert(kind):
    import jax.numpy as jnp
    import optax

    disc = amp.make_discriminator((16,))
    params = disc.init(jax.random.PRNGKey(0), jnp.zeros((1, 4)))
    expert = jax.random.normal(jax.random.PRNGKey(1), (64, 4)) + 2.0
    policy = jax.random.normal(jax.random.PRNGKey(2), (64, 4)) - 2.0
    opt = optax.adam(1e-2)
    st = opt.init(params)
    for _ in range(100):
        (loss, m), g = jax.value_and_grad(lambda p: amp.disc_loss(disc, p, expert, policy, kind=kind),
                                          has_aux=True)(params)
        up, st = opt.update(g, st)
        params = optax.apply_updates(params, up)
    assert np.isfinite(float(loss)) and float(m["d_expert"]) > 0 > float(m["d_policy"])
    assert float(amp.style_reward(disc, params, expert, kind).mean()) > float(
        amp.style_reward(disc, params, policy, kind).mean())


def test_logistic_style_reward_still_points_the_way_where_lsgan_is_flat():
    import jax.numpy as jnp

    # a one-layer "discriminator" whose logit is the input itself: D(x) = x
    class Identity:
        def apply(self, params, x):
            return x

    d = jnp.array([[-3.0], [-1.5], [0.0], [2.0], [40.0]])
    slope = {k: np.asarray(jax.vmap(jax.grad(lambda x: amp.style_reward(Identity(), None, x[None], k)[0]))(d))[:, 0]
             for k in amp.DISC_LOSSES}
    assert (slope["lsgan"][:2] == 0).all()  # D <= -1: no style signal at all
    assert (slope["logistic"][:4] > 0).all()  # softplus: rising wherever it is below its cap
    r = np.asarray(amp.style_reward(Identity(), None, d, "logistic"))
    np.testing.assert_allclose(r[:4], np.log1p(np.exp(np.asarray(d[:4, 0]))), rtol=1e-5)
    assert r[4] == pytest.approx(-np.log(1e-4))  # IsaacGymEnvs' cap
    with pytest.raises(ChatDynError, match="disc_loss 'wasserstein'"):
        amp.style_reward(Identity(), None, d, "wasserstein")


class _PoisonedEnv:
    """Wraps the env: at t == 2 every env returns NaN observations and rewards, as a broken
    simulation would; the trainer must mask them, count them and reset those envs."""

    def __init__(self, env):
        self._env = env

    def __getattr__(self, name):
        return getattr(self._env, name)

    def reset(self, key, path=None):
        return self._env.reset(key, path)

    def step(self, state, action):
        import jax.numpy as jnp

        s = self._env.step(state, action)
        poison = s.info["t"] == 2
        nan = jnp.where(poison, jnp.nan, 0.0)
        return dataclasses.replace(s, obs=s.obs + nan, reward=s.reward + nan)


@pytest.mark.slow
def test_tiny_train_masks_nonfinite_and_resumes_from_a_small_checkpoint(tmp_path):
    from chatdyn.pedestrian import executor, ppo
    from chatdyn.pedestrian.env import PedestrianEnv
    from chatdyn.pedestrian.motion.library import load_default_library
    from chatdyn.rl import checkpoint

    lib = load_default_library(clips=("motions/isaaclab_amp/humanoid_walk.npz",))
    env = _PoisonedEnv(PedestrianEnv(lib, ppo.TINY.env))
    trainer = ppo.make_train(dataclasses.replace(ppo.TINY, policy_ema=0.5), env=env)  # also a weight average
    init = trainer.init(jax.random.PRNGKey(0))
    learner, hist = trainer.train(jax.random.PRNGKey(0), ckpt_dir=str(tmp_path), iterations=2)
    assert int(learner.iteration) == 2 and len(hist) == 2
    for m in hist:
        for k in ("policy_loss", "value_loss", "disc_loss", "reward", "task_reward", "deviation"):
            assert np.isfinite(m[k]), (k, m)
    assert sum(m["nonfinite"] for m in hist) > 0  # poisoned samples were seen, counted and masked
    changed = [not np.allclose(a, b) for a, b in zip(jax.tree_util.tree_leaves(init.policy),
                                                      jax.tree_util.tree_leaves(learner.policy))]
    assert any(changed)
    seen = ppo.TINY.num_envs * ppo.TINY.rollout_len * 2 - sum(m["nonfinite"] for m in hist)
    assert float(learner.obs_stats.count) == seen  # masked samples stay out of the statistics
    assert np.isfinite(np.asarray(learner.obs_stats.mean)).all()
    # checkpoints every iteration (tiny), newest 2 kept; Adam moments stored as bfloat16
    assert checkpoint.list_steps(tmp_path) == [1, 2]
    import flax.serialization

    path = tmp_path / "ckpt_000000002.msgpack"
    leaves = flax.serialization.msgpack_restore(path.read_bytes())["state"]["leaves"]
    kinds = {str(np.asarray(v).dtype) for v in leaves.values()}
    assert "bfloat16" in kinds and "float32" in kinds
    # the file restores exactly (params) from its own config, also without the trainer
    restored, step, cfg, extra = ppo.restore_checkpoint_file(path)
    assert step == 2 and extra["env_steps"] == 2 * ppo.TINY.num_envs * ppo.TINY.rollout_len
    for a, b in zip(jax.tree_util.tree_leaves(learner.policy), jax.tree_util.tree_leaves(restored.policy)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    leaves = lambda t: [np.asarray(x) for x in jax.tree_util.tree_leaves(t)]  # noqa: E731
    for a, b in zip(leaves(learner.policy_avg), leaves(restored.policy_avg)):
        np.testing.assert_array_equal(a, b)
    pol = executor.load_policy(path)
    assert pol.hidden == ppo.TINY.policy_hidden and pol.env_config.traj_points == ppo.TINY.env.traj_points
    for a, b in zip(leaves(pol.params), leaves(learner.policy_avg)):  # a checkpoint runs as its export would
        np.testing.assert_array_equal(a, b)
    assert any(not np.allclose(a, b) for a, b in zip(leaves(learner.policy_avg), leaves(learner.policy)))
    # a second call resumes: step count continues, training goes on from the stored parameters
    learner2, hist2 = trainer.train(jax.random.PRNGKey(0), ckpt_dir=str(tmp_path), iterations=1)
    assert int(learner2.iteration) == 3 and hist2[0]["iteration"] == 3
    assert checkpoint.list_steps(tmp_path) == [2, 3]
    moved = [not np.allclose(a, b) for a, b in zip(jax.tree_util.tree_leaves(learner.policy),
                                                    jax.tree_util.tree_leaves(learner2.policy))]
    assert any(moved)
    assert float(learner2.obs_stats.count) > float(learner.obs_stats.count)
    # the average moved halfway from where it was toward the new policy
    for got, a, p in zip(leaves(learner2.policy_avg), leaves(learner.policy_avg), leaves(learner2.policy)):
        np.testing.assert_allclose(got, 0.5 * a + 0.5 * p, rtol=1e-5, atol=1e-7)
    # a call without the average resumes the same file (and drops it); one with it resumes a file without it
    plain = ppo.make_train(ppo.TINY, env=env)
    assert plain.init(jax.random.PRNGKey(0)).policy_avg is None
    got, _, _, _ = checkpoint.restore(tmp_path, plain.init(jax.random.PRNGKey(0)), optional=ppo.AVERAGE)
    assert got.policy_avg is None and int(got.iteration) == 3


def test_full_config_checkpoint_fits_15_mb(tmp_path):
    from chatdyn.pedestrian import features as Fe
    from chatdyn.pedestrian import humanoid as H
    from chatdyn.pedestrian import ppo

    cfg = ppo.FULL
    learner = ppo.init_learner(cfg, jax.random.PRNGKey(0), ppo.obs_size_of(cfg.env), H.NUM_JOINTS,
                               cfg.amp_window * Fe.AMP_FEATURE_SIZE)
    from chatdyn.rl import checkpoint

    path = checkpoint.save(tmp_path, 1, learner, config=cfg, compact=ppo._compact)
    assert path.stat().st_size < 15e6
    assert ppo.config_from_dict(checkpoint.read_config(path)[0]) == cfg


def test_disc_regularisation_terms():
    import jax.numpy as jnp

    disc = amp.make_discriminator((8, 4))
    params = disc.init(jax.random.PRNGKey(0), jnp.zeros((1, 3)))
    x = jax.random.normal(jax.random.PRNGKey(1), (16, 3))
    kernels = [params["params"][f"Dense_{i}"]["kernel"] for i in range(3)]
    base, _ = amp.disc_loss(disc, params, x, -x, logit_reg=0.0, weight_decay=0.0)
    wd, _ = amp.disc_loss(disc, params, x, -x, logit_reg=0.0, weight_decay=0.5)
    lr, _ = amp.disc_loss(disc, params, x, -x, logit_reg=0.5, weight_decay=0.0)
    np.testing.assert_allclose(float(wd - base), 0.5 * sum(float(jnp.sum(k**2)) for k in kernels), rtol=1e-4)
    np.testing.assert_allclose(float(lr - base), 0.5 * float(jnp.sum(kernels[-1] ** 2)), rtol=1e-4)


def test_task_weight_ramps_in():
    import dataclasses

    from chatdyn.pedestrian import ppo

    cfg = dataclasses.replace(ppo.TINY, task_warmup=10)
    assert [round(float(ppo.reward_weights(cfg, i)[0]), 4) for i in (0, 5, 10, 50)] == [0.0, 0.25, 0.5, 0.5]
    assert ppo.reward_weights(cfg, 0)[1] == cfg.w_amp
    assert float(ppo.reward_weights(ppo.TINY, 0)[0]) == ppo.TINY.w_task  # off by default
    # a checkpoint's config round-trips the new field; older configs without it get the default
    assert ppo.config_from_dict(dataclasses.asdict(cfg)).task_warmup == 10
    assert ppo.config_from_dict({"w_task": 0.5}).task_warmup == 0


@pytest.mark.slow
def test_disc_replay_ring_fills_one_slot_per_iteration():
    import dataclasses

    import jax.numpy as jnp

    from chatdyn.pedestrian import ppo

    cfg = dataclasses.replace(ppo.TINY, disc_replay=2, amp_window=3, disc_loss="logistic")  # the other loss's path
    trainer = ppo.make_train(cfg)
    learner = trainer.place(trainer.init(jax.random.PRNGKey(0)))
    env_state, hist = trainer.init_envs(jax.random.PRNGKey(1))
    # start windows: the start's own feature last, before it the clip frames that led to its start frame
    lib = trainer.env.library
    expert = amp.expert_features(lib)
    norm = (expert - expert.mean(0)) / (expert.std(0) + 1e-3)
    win, frame = np.asarray(hist["win"]), np.asarray(env_state.info["ref_frame"])
    ref = ~np.asarray(env_state.info["fallen_start"])
    assert ref.any() and win.shape[1] == 3
    for i in np.flatnonzero(ref):
        past = np.maximum(frame[i] + np.array([-2, -1]), lib.clip_start[lib.clip_id[frame[i]]])
        assert np.allclose(win[i, :2], norm[past], atol=1e-5)
    start = np.asarray(hist["replay"])
    assert start.shape == (cfg.num_envs, 2, hist["win"].shape[1] * hist["win"].shape[2])
    learner, env_state, hist, m = trainer.iteration(learner, env_state, hist)
    after1 = np.asarray(hist["replay"])
    assert np.isfinite(after1).all() and all(np.isfinite(m[k]) for k in ppo.LOSS_KEYS)
    assert not np.allclose(after1[:, 0], start[:, 0]) and np.array_equal(after1[:, 1], start[:, 1])
    learner, env_state, hist, m = trainer.iteration(learner, env_state, hist)
    after2 = np.asarray(hist["replay"])
    assert np.array_equal(after2[:, 0], after1[:, 0]) and not np.allclose(after2[:, 1], start[:, 1])
    assert int(learner.iteration) == 2 and float(jnp.isfinite(m["disc_loss"]))
    with pytest.raises(Exception, match="disc_replay"):
        ppo.make_train(dataclasses.replace(ppo.TINY, disc_replay=-1))
    with pytest.raises(ChatDynError, match="disc_loss 'wgan'"):  # before any env is built
        ppo.make_train(dataclasses.replace(ppo.TINY, disc_loss="wgan"), env=object())


def test_start_windows_take_the_clip_history_of_reference_starts():
    import jax.numpy as jnp

    from chatdyn.pedestrian import ppo

    expert = jnp.arange(10.0)[:, None] * jnp.ones((1, 2))  # frame k's feature is (k, k)
    clip_first = jnp.array([0] * 4 + [4] * 6)  # clips: frames 0-3 and 4-9
    cur = jnp.array([[50.0, 50.0], [60.0, 60.0], [70.0, 70.0]])
    w = np.asarray(ppo.start_windows(cur, jnp.array([8, 5, 8]), jnp.array([False, False, True]), expert,
                                     clip_first, 4))
    assert w.shape == (3, 4, 2)
    assert np.array_equal(w[0, :, 0], [5, 6, 7, 50])  # frames 5-7 led to frame 8
    assert np.array_equal(w[1, :, 0], [4, 4, 4, 60])  # clamped at its clip's first frame, not clip 0's
    assert np.array_equal(w[2, :, 0], [70, 70, 70, 70])  # a fallen start has no past: its own feature repeated
    assert np.array_equal(np.asarray(ppo.start_windows(cur, jnp.array([8, 5, 8]), jnp.array([False] * 3), expert,
                                                       clip_first, 1)), np.asarray(cur)[:, None])


def test_expert_sampling_clip_gives_every_clip_the_same_share():
    from types import SimpleNamespace

    from chatdyn.pedestrian import ppo

    lib = SimpleNamespace(clip_id=np.array([0] * 8 + [1] * 2 + [2] * 4))  # a long clip, a short one, a middle one
    starts = np.array([0, 1, 2, 3, 4, 5, 6, 8, 10, 11, 12])  # window starts: 7 in clip 0, 1 in 1, 3 in 2
    frame = ppo.expert_window_weights(lib, starts, "frame")
    assert np.allclose(frame, 1 / 11)
    clip = ppo.expert_window_weights(lib, starts, "clip")
    share = np.bincount(lib.clip_id[starts], weights=clip)
    assert np.allclose(share, 1 / 3) and np.isclose(clip.sum(), 1.0)
    assert np.allclose(clip[:7], clip[0])  # uniform within a clip
    with pytest.raises(ChatDynError, match="expert_sampling"):
        ppo.expert_window_weights(lib, starts, "speed")
    # the env's reference-state initialisation draws frames the same way
    from chatdyn.pedestrian.motion.library import sampling_weights

    per_frame = sampling_weights(lib.clip_id, "clip")
    assert np.allclose(np.bincount(lib.clip_id, weights=per_frame), 1 / 3)
    with pytest.raises(ValueError, match="sampling"):
        sampling_weights(lib.clip_id, "speed")
    # on the shared library: the long slow walks stop dominating the expert side
    from chatdyn.pedestrian.motion.library import load_default_library

    real = load_default_library()
    s = real.window_starts(2)
    fast = np.array([("run" in n or "jog" in n) for n in real.names])[real.clip_id[s]]
    assert ppo.expert_window_weights(real, s, "frame")[fast].sum() < 0.05
    assert ppo.expert_window_weights(real, s, "clip")[fast].sum() > 0.3
    # "mixed": half of each, so the fast share lies between them
    mixed = ppo.expert_window_weights(real, s, "mixed")
    assert np.isclose(mixed.sum(), 1.0) and np.isclose(mixed[fast].sum(), 0.5 * (
        ppo.expert_window_weights(real, s, "frame")[fast].sum() + ppo.expert_window_weights(real, s, "clip")[fast].sum()))


@pytest.mark.slow
def test_warm_start_holds_the_exported_policy_while_critic_and_discriminator_learn(tmp_path):
    from chatdyn.pedestrian import executor, ppo
    from chatdyn.rl import normalize

    cfg = dataclasses.replace(ppo.TINY, policy_warmup=2)
    trainer = ppo.make_train(cfg)
    src = trainer.init(jax.random.PRNGKey(7))  # stands in for an exported policy
    stats = normalize.RunningStats(src.obs_stats.count + 100.0, src.obs_stats.mean + 0.5, src.obs_stats.m2 + 100.0)
    export = executor.as_policy({"policy": src.policy, "obs_stats": normalize.to_stored(stats)}, cfg.env)
    warm = ppo.warm_start_from(export, cfg)
    fresh = trainer.init(jax.random.PRNGKey(0))
    learner, hist = trainer.train(jax.random.PRNGKey(0), ckpt_dir=str(tmp_path), iterations=2, warm_start=warm)
    assert int(learner.iteration) == 2 and all(np.isfinite(m["value_loss"]) for m in hist)
    for a, b in zip(jax.tree_util.tree_leaves(src.policy), jax.tree_util.tree_leaves(learner.policy)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))  # held through the warm-up
    for part in ("value", "disc"):
        assert any(not np.allclose(a, b) for a, b in zip(jax.tree_util.tree_leaves(getattr(fresh, part)),
                                                          jax.tree_util.tree_leaves(getattr(learner, part)))), part
    assert float(learner.obs_stats.count) > float(stats.count)  # the export's statistics, updated
    # the next call resumes the checkpoint (the warm start is not applied again) and the policy moves
    learner2, _ = trainer.train(jax.random.PRNGKey(0), ckpt_dir=str(tmp_path), iterations=1, warm_start=warm)
    assert int(learner2.iteration) == 3
    assert any(not np.allclose(a, b) for a, b in zip(jax.tree_util.tree_leaves(src.policy),
                                                      jax.tree_util.tree_leaves(learner2.policy)))


def test_warm_start_refuses_an_export_of_another_layout():
    from chatdyn.errors import ChatDynError
    from chatdyn.pedestrian import executor, ppo
    from chatdyn.rl import normalize

    obs_size, action_size = ppo.sizes_of(ppo.TINY)
    src = ppo.init_learner(ppo.TINY, jax.random.PRNGKey(0), obs_size, action_size, 4)
    payload = {"policy": src.policy, "obs_stats": normalize.to_stored(src.obs_stats)}
    ppo.warm_start_from(executor.as_policy(payload, ppo.TINY.env), ppo.TINY)  # the matching layout is taken
    wider = dataclasses.replace(ppo.TINY, policy_hidden=(64, 32))
    with pytest.raises(ChatDynError, match="policy layout differs"):
        ppo.warm_start_from(executor.as_policy(payload, ppo.TINY.env), wider)
    other_pd = dataclasses.replace(ppo.TINY.env, pd_offset="pose" if ppo.TINY.env.pd_offset == "range" else "range")
    with pytest.raises(ChatDynError, match="pd_offset"):
        ppo.warm_start_from(executor.as_policy(payload, other_pd), ppo.TINY)


def test_init_policy_refuses_a_run_that_already_has_a_checkpoint(tmp_path, capsys):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("train_pedestrian", Path(__file__).parents[1] / "train" / "train_pedestrian.py")
    tp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tp)
    (tmp_path / "ckpt_000000003.msgpack").write_bytes(b"")
    with pytest.raises(SystemExit):
        tp.main(["--config", "tiny", "--ckpt", str(tmp_path), "--iterations", "1", "--init-policy", str(tmp_path / "p")])
    assert "already holds checkpoint 3" in capsys.readouterr().err


@pytest.mark.slow
def test_no_amp_baseline_trains_on_the_task_reward_alone(tmp_path):
    """`train_pedestrian.py --no-amp` (the PPO-without-AMP baseline of the FID table): no style
    reward, the discriminator is never updated, the reward is the weighted task reward."""
    from chatdyn.pedestrian import ppo
    from chatdyn.pedestrian.env import PedestrianEnv
    from chatdyn.pedestrian.motion.library import load_default_library

    cfg = dataclasses.replace(ppo.TINY, use_amp=False)
    lib = load_default_library(clips=("motions/isaaclab_amp/humanoid_walk.npz",))
    trainer = ppo.make_train(cfg, env=PedestrianEnv(lib, cfg.env))
    init = trainer.init(jax.random.PRNGKey(1))
    learner, hist = trainer.train(jax.random.PRNGKey(1), ckpt_dir=str(tmp_path), iterations=2)
    for m in hist:
        assert m["style_reward"] == 0.0 and "disc_loss" not in m
        assert m["task_reward"] > 0.0
        assert m["reward"] == pytest.approx(cfg.w_task * m["task_reward"], rel=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(init.disc), jax.tree_util.tree_leaves(learner.disc)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    moved = [not np.allclose(a, b) for a, b in zip(jax.tree_util.tree_leaves(init.policy),
                                                    jax.tree_util.tree_leaves(learner.policy))]
    assert any(moved)


def test_mirror_loss_makes_the_policy_answer_the_reflected_observation_with_the_reflected_action():
    import jax.numpy as jnp
    import optax

    from chatdyn.pedestrian import features as Fe
    from chatdyn.pedestrian import ppo
    from chatdyn.rl import normalize
    from chatdyn.rl.networks import make_mlp

    obs_m = tuple(map(jnp.asarray, Fe.observation_mirror(4, 20)))
    act_m = tuple(map(jnp.asarray, Fe.action_mirror()))
    size = Fe.PROPRIO_SIZE + 8 + 20
    net = make_mlp((32,), 28, act="tanh", out_scale=1.0)
    params = net.init(jax.random.PRNGKey(0), jnp.zeros((1, size)))
    obs = jax.random.normal(jax.random.PRNGKey(1), (256, size))
    stats = normalize.update(normalize.init(size), obs)
    w = jnp.ones(256).at[:64].set(0.0)  # masked samples count for nothing

    def loss(p, o=obs):
        return ppo.mirror_loss(lambda x: net.apply(p, x), stats, o, w, obs_m, act_m)

    before = float(loss(params))
    opt = optax.adam(3e-3)
    st = opt.init(params)
    for _ in range(300):
        g = jax.grad(loss)(params)
        up, st = opt.update(g, st)
        params = optax.apply_updates(params, up)
    held_out = jax.random.normal(jax.random.PRNGKey(2), (256, size))
    assert before > 0.1 and float(loss(params)) < 0.05 * before
    assert float(loss(params, held_out)) < 0.2 * before  # equivariance learnt, not the samples
    # masked samples do not enter: poisoning them changes nothing
    assert float(loss(params, obs.at[:64].set(1e3))) == pytest.approx(float(loss(params)), rel=1e-5)
    with pytest.raises(ChatDynError, match="mirror_weight"):
        ppo.make_train(dataclasses.replace(ppo.TINY, mirror_weight=1.0, hierarchy="skill"), env=object())

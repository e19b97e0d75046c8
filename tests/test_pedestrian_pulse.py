"""PULSE distillation (pulse.py): Gaussian KL, the student's pure functions, teacher checks, a tiny DAgger run
(learning, masking, checkpoint, resume, export) and the CLI.

One MJX compile (the distillation iteration on a one-clip imitation env) is shared by the module-scoped fixtures;
the CLI run on a path-following teacher compiles its own and is the one slow test."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from chatdyn.errors import ChatDynError
from chatdyn.map import data_dir
from chatdyn.pedestrian import features as Fe
from chatdyn.pedestrian import humanoid as H
from chatdyn.pedestrian import pulse

ROOT = Path(__file__).resolve().parents[1]
needs_data = pytest.mark.skipif(not (data_dir() / "motions").exists(), reason="shared motion data not present")
ITERS = 16


def test_gaussian_kl_is_zero_for_identical_and_grows_with_the_mean_gap():
    mu, ls = jnp.array([0.3, -1.0, 2.0]), jnp.array([-0.5, 0.0, 0.7])
    assert float(pulse.gaussian_kl(mu, ls, mu, ls)) == pytest.approx(0.0, abs=1e-6)
    kls = [float(pulse.gaussian_kl(mu + d, ls, mu, ls)) for d in (0.1, 0.5, 1.0, 2.0)]
    assert all(0 < a < b for a, b in zip(kls, kls[1:]))
    # closed form for a unit prior: 0.5 * (sigma^2 + mu^2 - 1 - 2 log sigma), summed over dimensions
    want = 0.5 * np.sum(np.exp(2 * ls) + mu ** 2 - 1 - 2 * ls)
    assert float(pulse.gaussian_kl(mu, ls, jnp.zeros(3), jnp.zeros(3))) == pytest.approx(float(want), rel=1e-5)


def _tiny_student(obs_size=Fe.PROPRIO_SIZE + 10):
    nets = pulse.nets_of(pulse.TINY, H.NUM_JOINTS)
    params = pulse.init_params(nets, jax.random.PRNGKey(0), obs_size)
    from chatdyn.rl import normalize

    obs = jax.random.normal(jax.random.PRNGKey(1), (6, obs_size)) * 2.0 + 0.5
    stats = normalize.update(normalize.init(obs_size), obs)
    return nets, params, stats, obs


def test_student_functions_are_jittable_and_vmappable():
    nets, params, stats, obs = _tiny_student()
    act = jax.jit(pulse.student_action, static_argnames="nets")
    batched = np.asarray(act(params, stats, obs, nets=nets))
    one_by_one = np.asarray(jax.vmap(lambda o: pulse.student_action(params, stats, o, nets))(obs))
    assert batched.shape == (6, H.NUM_JOINTS)
    np.testing.assert_allclose(batched, one_by_one, atol=1e-6)
    # the deterministic student decodes z = mu_p + mu_e: a prior residual of mu_e gives the same action
    mu, _, mu_p, _, _ = pulse.posterior(params, stats, obs, nets)
    dec = jax.jit(jax.vmap(pulse.prior_decode, in_axes=(None, None, 0, 0, None)), static_argnums=4)
    np.testing.assert_allclose(np.asarray(dec(params, stats, obs, mu - mu_p, nets)), batched, atol=1e-5)
    # prior_decode reads proprioception only: the full observation or its first PROPRIO_SIZE values alike
    r = jnp.ones((6, nets.latent_dim))
    np.testing.assert_allclose(np.asarray(pulse.prior_decode(params, stats, obs, r, nets)),
                               np.asarray(pulse.prior_decode(params, stats, obs[:, :Fe.PROPRIO_SIZE], r, nets)),
                               atol=1e-6)


def test_loss_masks_weightless_samples():
    nets, params, stats, obs = _tiny_student()
    label = jnp.zeros((6, H.NUM_JOINTS))
    w = jnp.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    key = jax.random.PRNGKey(2)
    clean, m = pulse.distill_loss(params, stats, obs, label, w, key, nets, 0.01)
    junk, _ = pulse.distill_loss(params, stats, obs, label.at[3:].set(1e3), w, key, nets, 0.01)
    assert np.isfinite(float(clean)) and float(m["action_mse"]) < 1.0 and float(m["kl"]) >= 0
    assert float(junk) == float(clean)  # weightless samples change nothing
    g = jax.grad(lambda p: pulse.distill_loss(p, stats, obs, label.at[3:].set(1e3), w, key, nets, 0.01)[0])(params)
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(g))


def _imitation_teacher_file(path: Path, head_gain: float = 50.0) -> Path:
    """A fixed tiny imitator (untrained, its head scaled up so its actions are not all ~0) as a weight file."""
    from chatdyn.pedestrian import imitation as I
    from chatdyn.pedestrian import ppo
    from chatdyn.rl import checkpoint, normalize

    cfg = dataclasses.replace(ppo.TINY, task="imitate", use_amp=False)
    pol = jax.tree_util.tree_map(np.asarray, ppo.init_learner(cfg, jax.random.PRNGKey(0), I.OBS_SIZE, H.NUM_JOINTS,
                                                              1).policy)
    head = pol["mlp"]["params"][f"Dense_{len(cfg.policy_hidden)}"]
    head["kernel"] = head["kernel"] * head_gain
    checkpoint.save_params(path, {"policy": pol, "obs_stats": normalize.to_stored(normalize.init(I.OBS_SIZE))},
                           meta={"config": dataclasses.asdict(cfg)})
    return path


def _follow_teacher(**cfg_changes):
    from chatdyn.pedestrian import executor, ppo
    from chatdyn.rl import normalize

    cfg = dataclasses.replace(ppo.TINY, **cfg_changes)
    obs = ppo.obs_size_of(cfg.env)
    learner = ppo.init_learner(cfg, jax.random.PRNGKey(3), obs, H.NUM_JOINTS, 1)
    return executor.Policy(learner.policy, normalize.init(obs), cfg.env, {"config": dataclasses.asdict(cfg)})


class _PoisonedEnv:
    """At t == 3 every env returns NaN observations, as a broken simulation would: the distiller must mask
    those samples, count them and reset the envs."""

    def __init__(self, env):
        self._env = env

    def __getattr__(self, name):
        return getattr(self._env, name)

    def reset(self, key, path=None):
        return self._env.reset(key, path)

    def step(self, state, action):
        s = self._env.step(state, action)
        return dataclasses.replace(s, obs=s.obs + jnp.where(s.info["t"] == 3, jnp.nan, 0.0))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny distillation of a fixed imitator on a one-clip imitation env: ITERS iterations, then one resumed."""
    from chatdyn.pedestrian import imitation as I
    from chatdyn.pedestrian.motion.library import DEFAULT_CLIPS, load_default_library

    tmp = tmp_path_factory.mktemp("pulse")
    teacher = _imitation_teacher_file(tmp / "teacher.msgpack")
    policy, task = pulse.load_teacher(teacher)
    env = _PoisonedEnv(I.make_imitation_env(policy.env_config, load_default_library(clips=DEFAULT_CLIPS[:1])))
    distiller = pulse.make_distill(pulse.TINY, teacher, env=env)
    ckpt = tmp / "ck"
    state, hist = distiller.train(jax.random.PRNGKey(0), ckpt_dir=str(ckpt), iterations=ITERS)
    state2, hist2 = distiller.train(jax.random.PRNGKey(0), ckpt_dir=str(ckpt), iterations=1)
    return {"tmp": tmp, "teacher": teacher, "task": task, "distiller": distiller, "ckpt": ckpt, "state": state,
            "hist": hist, "state2": state2, "hist2": hist2}


@needs_data
def test_distillation_learns_the_teacher(run):
    hist = run["hist"]
    assert run["task"] == "imitate" and len(hist) == ITERS
    keys = ("action_mse", "kl", "loss", "fresh_mse", "episodes_ended", "mean_episode_len", "deviation", "fell",
            "nonfinite", "iteration", "wall_s")
    for m in hist:
        assert all(np.isfinite(m[k]) for k in keys), m
    assert [m["iteration"] for m in hist] == list(range(1, ITERS + 1))
    # the teacher drives the first teacher_iterations rollouts, the student the others
    assert [m["teacher_driven"] for m in hist] == [1.0] * pulse.TINY.teacher_iterations + [0.0] * (
        ITERS - pulse.TINY.teacher_iterations)
    first, last = hist[0]["action_mse"], np.mean([m["action_mse"] for m in hist[-3:]])
    assert last < 0.5 * first, [round(m["action_mse"], 4) for m in hist]
    assert np.mean([m["fresh_mse"] for m in hist[-3:]]) < hist[0]["fresh_mse"]
    # poisoned samples were masked and counted; their envs restarted (episodes of 3 steps at most)
    assert sum(m["nonfinite"] for m in hist) > 0
    assert all(m["mean_episode_len"] <= pulse.TINY.rollout_len for m in hist[1:])


@needs_data
def test_checkpoints_resume_and_restore(run):
    from chatdyn.rl import checkpoint

    assert checkpoint.list_steps(run["ckpt"]) == [ITERS, ITERS + 1]  # every iteration (tiny), newest 2 kept
    assert int(run["state2"].iteration) == ITERS + 1 and run["hist2"][0]["iteration"] == ITERS + 1
    moved = [not np.allclose(a, b) for a, b in zip(jax.tree_util.tree_leaves(run["state"].params),
                                                    jax.tree_util.tree_leaves(run["state2"].params))]
    assert any(moved)
    restored, step, cfg, extra = pulse.restore_checkpoint_file(run["ckpt"] / f"ckpt_{ITERS + 1:09d}.msgpack")
    assert step == ITERS + 1 and pulse.config_from_dict(cfg) == pulse.TINY
    assert extra["teacher_task"] == "imitate" and extra["teacher"] == str(run["teacher"])
    for a, b in zip(jax.tree_util.tree_leaves(run["state2"].params), jax.tree_util.tree_leaves(restored.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@needs_data
def test_a_change_of_ema_decay_between_calls_restores(run, tmp_path):
    """A checkpoint without a moving average, resumed by a run that keeps one, starts it at its weights; one
    with it, restored by a run without it, drops it; any other layout is still refused."""
    from chatdyn.rl import checkpoint

    d = run["distiller"]
    path = run["ckpt"] / f"ckpt_{ITERS + 1:09d}.msgpack"
    with_ema = pulse._init_state(d.nets, pulse._optimizer(pulse.TINY), jax.random.PRNGKey(0), d.env.obs_size, ema=True)
    state, step, _, _ = pulse._restore_file(path, with_ema)
    assert step == ITERS + 1 and state.ema is not None
    for a, b in zip(jax.tree_util.tree_leaves(state.ema), jax.tree_util.tree_leaves(run["state2"].params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    averaged = dataclasses.replace(state, ema=jax.tree_util.tree_map(lambda x: x + 1.0, state.params))
    checkpoint.save(tmp_path, ITERS + 1, averaged, config=pulse.TINY, keep=1)
    back = d.restore(str(tmp_path))  # TINY keeps no average
    assert back.ema is None
    again, _, _, _ = pulse._restore_file(tmp_path / f"ckpt_{ITERS + 1:09d}.msgpack", with_ema)
    a, b = jax.tree_util.tree_leaves(again.ema)[0], jax.tree_util.tree_leaves(state.params)[0]
    np.testing.assert_allclose(np.asarray(a), np.asarray(b) + 1.0)
    other = pulse._init_state(dataclasses.replace(d.nets, latent_dim=3), pulse._optimizer(pulse.TINY),
                              jax.random.PRNGKey(0), d.env.obs_size)
    with pytest.raises(ChatDynError, match="shape"):
        pulse._restore_file(path, other)


@needs_data
def test_export_round_trip(run):
    d, state = run["distiller"], run["state2"]
    out = d.export(run["tmp"] / "student.msgpack", state, command="test")
    s = pulse.load_student(out)
    assert (s.latent_dim, s.action_size, s.obs_size) == (pulse.TINY.latent_dim, H.NUM_JOINTS, d.env.obs_size)
    assert (s.encoder_hidden, s.prior_hidden, s.decoder_hidden) == (pulse.TINY.encoder_hidden,
                                                                    pulse.TINY.prior_hidden, pulse.TINY.decoder_hidden)
    assert s.env_config == d.teacher.env_config and s.teacher_task == "imitate"
    assert s.meta["iteration"] == ITERS + 1 and s.meta["teacher"] == str(run["teacher"])
    obs = d.init_envs(jax.random.PRNGKey(5)).obs
    want = pulse.student_action(state.params, d.teacher.obs_stats, obs, d.nets)
    got = pulse.student_action(s.tree(), s.obs_stats, obs, s.nets)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-6)
    assert np.isfinite(np.asarray(got)).all()
    with pytest.raises(ChatDynError, match="not a distilled PULSE student"):
        pulse.load_student(run["teacher"])
    junk = run["tmp"] / "junk.msgpack"
    junk.write_bytes(b"not msgpack at all")
    with pytest.raises(ChatDynError, match="not a distilled PULSE student"):
        pulse.load_student(junk)
    with pytest.raises(ChatDynError, match="not a teacher"):
        pulse.load_teacher(out)


@needs_data
def test_teacher_picks_its_env_and_hierarchical_teachers_are_refused(tmp_path):
    from chatdyn.pedestrian import imitation as I
    from chatdyn.pedestrian import ppo
    from chatdyn.pedestrian.env import PedestrianEnv
    from chatdyn.rl import checkpoint, normalize

    follow = pulse.make_distill(pulse.TINY, _follow_teacher())
    assert type(follow.env) is PedestrianEnv and follow.teacher_task == "follow"
    assert follow.env.obs_size == ppo.obs_size_of(ppo.TINY.env)
    imit = pulse.make_distill(pulse.TINY, _imitation_teacher_file(tmp_path / "t.msgpack"))
    assert isinstance(imit.env, I.ImitationEnv) and imit.teacher_task == "imitate"
    with pytest.raises(ChatDynError, match="hierarchical"):
        pulse.make_distill(pulse.TINY, dataclasses.replace(_follow_teacher(), low=object()))
    skill = tmp_path / "skill.msgpack"
    pol = _follow_teacher()
    checkpoint.save_params(skill, {"policy": pol.params, "obs_stats": normalize.to_stored(pol.obs_stats)},
                           meta={"config": dataclasses.asdict(dataclasses.replace(ppo.TINY, hierarchy="skill"))})
    with pytest.raises(ChatDynError, match="hierarchical"):
        pulse.load_teacher(skill)
    with pytest.raises(ChatDynError, match="minibatches"):
        pulse.make_distill(dataclasses.replace(pulse.TINY, minibatches=3), _follow_teacher())
    # a teacher whose widths do not fit the env it claims
    with pytest.raises(ChatDynError, match="maps"):
        pulse.make_distill(pulse.TINY, _follow_teacher(env=dataclasses.replace(ppo.TINY.env, traj_points=5)),
                           env=follow.env)


def test_cli_errors_are_one_line(tmp_path, capsys):
    sys.path.insert(0, str(ROOT / "train"))
    import distill_pedestrian

    with pytest.raises(SystemExit):
        distill_pedestrian.main(["--teacher", str(tmp_path / "x"), "--ckpt", str(tmp_path / "ck")])
    assert "--minutes or --iterations" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        distill_pedestrian.main(["--teacher", str(tmp_path / "x"), "--ckpt", str(tmp_path / "ck"), "--iterations", "1"])
    assert "no such file" in capsys.readouterr().err
    bad = tmp_path / "bad.msgpack"
    bad.write_bytes(b"junk")
    with pytest.raises(SystemExit):
        distill_pedestrian.main(["--teacher", str(bad), "--ckpt", str(tmp_path / "ck"), "--iterations", "1",
                                 "--set", "kl_weight=0.1"])
    assert "not a msgpack policy file" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        distill_pedestrian.main(["--teacher", str(bad), "--ckpt", str(tmp_path / "ck"), "--iterations", "1",
                                 "--set", "nope=1"])
    assert "no field 'nope'" in capsys.readouterr().err


@needs_data
@pytest.mark.slow
def test_cli_distils_a_path_follower_resumes_and_exports(tmp_path, capsys):
    """Use (b): a path-following teacher on the path env, end to end through the CLI."""
    from chatdyn.rl import checkpoint, normalize

    sys.path.insert(0, str(ROOT / "train"))
    import distill_pedestrian

    pol = _follow_teacher()
    teacher = tmp_path / "follow.msgpack"
    checkpoint.save_params(teacher, {"policy": pol.params, "obs_stats": normalize.to_stored(pol.obs_stats)},
                           meta={"config": pol.meta["config"]})
    ck, out, log = tmp_path / "ck", tmp_path / "student.msgpack", tmp_path / "log.jsonl"
    # a moving average of the weights (decay 0.5: it trails the weights visibly after 3 iterations) is exported
    base = ["--teacher", str(teacher), "--config", "tiny", "--ckpt", str(ck), "--log", str(log), "--set",
            "ema_decay=0.5"]
    assert distill_pedestrian.main([*base, "--iterations", "2", "--set", "teacher_iterations=1"]) == 0
    before = pulse.restore_checkpoint_file(ck / f"ckpt_{2:09d}.msgpack")[0]
    assert distill_pedestrian.main([*base, "--iterations", "1", "--export", str(out)]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines() if x.startswith("{")]
    rows = [x for x in lines if "done" not in x]
    assert [r["iteration"] for r in rows] == [1, 2, 3] and [r["teacher_driven"] for r in rows] == [1.0, 0.0, 0.0]
    assert all(np.isfinite(r[k]) for r in rows for k in ("action_mse", "kl", "loss", "deviation", "fell"))
    done = [x for x in lines if x.get("done")]
    assert [d["iteration"] for d in done] == [2, 3] and done[-1]["export"] == str(out)
    assert len(log.read_text().splitlines()) == 3
    s = pulse.load_student(out)
    assert s.teacher_task == "follow" and s.meta["iteration"] == 3 and "--export" in s.meta["command"]
    assert s.obs_size == pol.obs_stats.mean.shape[0] and s.env_config == pol.env_config
    after = pulse.restore_checkpoint_file(ck / f"ckpt_{3:09d}.msgpack")[0]
    leaves = lambda t: [np.asarray(x) for x in jax.tree_util.tree_leaves(t)]  # noqa: E731
    for got, e0, p1 in zip(leaves(s.params), leaves(before.ema), leaves(after.params)):
        np.testing.assert_allclose(got, 0.5 * e0 + 0.5 * p1, rtol=1e-5, atol=1e-6)
    assert any(not np.allclose(a, b) for a, b in zip(leaves(s.params), leaves(after.params)))
    # an empty --ckpt started from the export: its weights and iteration count, nothing trained
    out2 = tmp_path / "again.msgpack"
    again = ["--teacher", str(teacher), "--config", "tiny", "--ckpt", str(tmp_path / "ck2"), "--iterations", "0",
             "--init-student", str(out), "--export", str(out2)]
    assert distill_pedestrian.main(again) == 0
    s2 = pulse.load_student(out2)
    assert s2.meta["iteration"] == 3
    for a, b in zip(leaves(s2.params), leaves(s.params)):
        np.testing.assert_array_equal(a, b)
    capsys.readouterr()
    with pytest.raises(SystemExit):  # a student of another shape
        distill_pedestrian.main([*again[:-2], "--set", "latent_dim=4", "--ckpt", str(tmp_path / "ck3")])
    err = capsys.readouterr().err.strip().splitlines()
    assert "a student of shape" in err[-1] and "this run distils into" in err[-1]

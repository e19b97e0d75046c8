"""The motion-imitation task (imitation.py): reference, goal observation, reward, termination, training, eval."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from chatdyn.errors import ChatDynError
from chatdyn.pedestrian import features as Fe
from chatdyn.pedestrian import imitation as I
from chatdyn.pedestrian.env import EnvConfig
from chatdyn.pedestrian.motion.library import DEFAULT_CLIPS, load_default_library

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def env():
    return I.make_imitation_env(EnvConfig(episode_steps=40), load_default_library(clips=DEFAULT_CLIPS[:1]))


@pytest.fixture(scope="module")
def fns(env):
    return jax.jit(env.reset_at), jax.jit(env.step)


def test_start_on_a_frame_matches_its_reference(env, fns):
    s = fns[0](jnp.int32(10))
    dist, local, vel, terms = env.errors(s.pipeline_state, 10, s.info["ref_off"])
    assert float(dist) < 1e-4 and float(local) < 1e-4 and float(vel) < 1e-3
    np.testing.assert_allclose(np.asarray(terms), 1.0, atol=1e-4)
    # against another frame of the clip the distance is that of the motion between them
    far, _, _, _ = env.errors(s.pipeline_state, 25, s.info["ref_off"])
    assert float(far) > 0.1


def test_goal_observation_is_the_next_frame_in_the_heading_frame(env, fns):
    s = fns[0](jnp.int32(10))
    ref = I.reference_kinematics(env.library)
    assert s.obs.shape == (I.OBS_SIZE,) and np.isfinite(np.asarray(s.obs)).all()
    dpos = np.asarray(s.obs[Fe.PROPRIO_SIZE: Fe.PROPRIO_SIZE + 45]).reshape(15, 3)
    yaw = float(Fe.heading(jnp.asarray(ref["quat"][10, 0])))
    c, si = np.cos(yaw), np.sin(yaw)
    world = ref["pos"][11] - ref["pos"][10]
    want = np.stack([c * world[:, 0] + si * world[:, 1], -si * world[:, 0] + c * world[:, 1], world[:, 2]], -1)
    np.testing.assert_allclose(dpos, want, atol=1e-4)


def test_reference_targets_track_better_than_wrong_ones_and_losing_ends_the_episode(env, fns):
    reset, step = fns
    lib, mid, half = env.library, env.base._act_mid, env.base._act_half

    def run(action_of, n=6):
        s = reset(jnp.int32(10))
        for _ in range(n):
            s = step(s, action_of(s))
        return s

    oracle = run(lambda s: (jnp.asarray(lib.qpos)[env._next(s.info["ref_i"]), 7:] - mid) / half)
    wrong = run(lambda s: -jnp.ones(env.action_size))
    assert int(oracle.info["ref_i"]) == 16  # the reference clock runs with the control steps
    assert float(oracle.metrics["deviation"]) < float(wrong.metrics["deviation"])
    assert float(oracle.reward) > float(wrong.reward)
    # a reference 1 m away: lost at once, not truncated
    s = reset(jnp.int32(10))
    s = step(dataclasses.replace(s, info=dict(s.info, ref_off=s.info["ref_off"] + 1.0)), jnp.zeros(env.action_size))
    assert float(s.done) == 1.0 and float(s.info["truncation"]) == 0.0


def test_the_clips_last_frame_truncates(env, fns):
    reset, step = fns
    last = int(env.library.clip_start[0] + env.library.clip_len[0] - 1)
    s = step(reset(jnp.int32(last - 1)), (jnp.asarray(env.library.qpos[last, 7:]) - env.base._act_mid)
             / env.base._act_half)
    assert int(s.info["ref_i"]) == last
    assert float(s.done) == 1.0 and float(s.info["truncation"]) == 1.0


def test_path_env_contract_is_kept(env):
    with pytest.raises(ValueError, match="follows library clips"):
        env.reset(jax.random.PRNGKey(0), jnp.zeros((400, 2)))


@pytest.mark.slow
def test_imitator_trains_exports_and_evaluates(tmp_path):
    sys.path.insert(0, str(ROOT / "train"))
    sys.path.insert(0, str(ROOT / "eval"))
    import pedestrian_imitation_eval as PIE
    import train_pedestrian

    from chatdyn.pedestrian import executor

    out = tmp_path / "imit.msgpack"
    rc = train_pedestrian.main(["--config", "tiny", "--task", "imitate", "--no-amp", "--ckpt", str(tmp_path / "ck"),
                                "--iterations", "1", "--export", str(out)])
    assert rc == 0 and out.exists()
    pol = I.load_imitator(out)
    assert pol.env_config.episode_steps == 20
    with pytest.raises(ChatDynError, match="motion imitator"):
        executor.load_policy(out)
    with pytest.raises(ChatDynError, match="not a motion imitator"):
        I.load_imitator(ROOT / "src/chatdyn/pedestrian/weights/policy.msgpack")
    res = PIE.evaluate(str(out), starts=1, seconds=1.0)
    assert len(res["clips"]) == 16 and res["frames_tracked"] > 0
    assert 0.0 <= res["success"] <= 1.0 and res["mpjpe_g_mm"] > 0

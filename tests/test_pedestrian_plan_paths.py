"""Training paths from the planner's pedestrian plans, and the env's pool of them."""

from __future__ import annotations

import dataclasses

import jax
import numpy as np
import pytest

from chatdyn.errors import ChatDynError
from chatdyn.map import data_dir
from chatdyn.pedestrian.plan_paths import planner_paths, to_local


def test_to_local_starts_at_origin_along_x_and_holds_the_end():
    t = np.arange(0, 2.01, 0.1)
    heading = 0.7
    x = 5.0 + 1.2 * t * np.cos(heading)
    y = -3.0 + 1.2 * t * np.sin(heading)
    p = to_local(t, x, y, heading, 90)
    assert p.shape == (90, 2) and p.dtype == np.float32
    np.testing.assert_allclose(p[0], 0.0, atol=1e-6)
    np.testing.assert_allclose(p[30], [1.2, 0.0], atol=1e-5)  # 1 s later, straight ahead
    np.testing.assert_allclose(p[60:], np.repeat(p[60:61], 30, 0))  # 2 s plan: held at its end


def test_planner_paths_are_deterministic_walkable_paths():
    a = planner_paths(8, 120, seed=3)
    b = planner_paths(8, 120, seed=3)
    assert a.shape == (8, 120, 2) and np.isfinite(a).all()
    np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(a[:, 0], 0.0, atol=1e-5)
    speed = np.linalg.norm(np.diff(a, axis=1), axis=2) * 30.0
    assert speed.max() < 6.0  # pedestrian speeds, not vehicle ones
    moving = np.linalg.norm(a[:, 15], axis=1) > 0.2
    assert moving.sum() >= 4  # most planned pedestrians walk
    ahead = np.abs(np.arctan2(a[moving, 15, 1], a[moving, 15, 0]))
    assert np.median(ahead) < 0.5  # they set off along their planned heading (+x in the local frame)
    with pytest.raises(ChatDynError, match="n >= 1"):
        planner_paths(0, 120)


@pytest.mark.slow
@pytest.mark.skipif(not (data_dir() / "motions").exists(), reason="shared motion data not present")
def test_env_draws_training_paths_from_the_pool():
    from chatdyn.pedestrian.env import EnvConfig, PedestrianEnv, path_len_of
    from chatdyn.pedestrian.motion.library import load_default_library

    cfg = EnvConfig(episode_steps=20, traj_points=4, plan_path_prob=1.0)
    pool = planner_paths(2, path_len_of(cfg), seed=1)
    env = PedestrianEnv(load_default_library(), cfg, path_pool=pool)
    s = jax.jit(env.reset)(jax.random.PRNGKey(4))
    path = np.asarray(s.info["path"])
    from chatdyn.pedestrian import features as Fe

    yaw = float(Fe.heading(s.pipeline_state.qpos[3:7]))  # the start pose's yaw, as reset rotates the path
    c, si = np.cos(yaw), np.sin(yaw)
    local = (path - path[0]) @ np.array([[c, -si], [si, c]])
    assert min(np.abs(local - pool[k]).max() for k in range(2)) < 1e-4
    with pytest.raises(ValueError, match="path_pool"):
        PedestrianEnv(load_default_library(), cfg, path_pool=np.zeros((2, 5, 2)))
    off = dataclasses.replace(cfg, plan_path_prob=0.0)
    s2 = jax.jit(PedestrianEnv(load_default_library(), off, path_pool=pool).reset)(jax.random.PRNGKey(4))
    local2 = np.asarray(s2.info["path"]) - np.asarray(s2.info["path"])[0]
    assert min(np.abs(local2 - pool[k]).max() for k in range(2)) > 1e-2  # prob 0: random paths

"""The PD action space: where action 0 puts the joints, and that the whole range stays reachable."""

import dataclasses

import numpy as np
import pytest

from chatdyn.pedestrian import humanoid as H
from chatdyn.pedestrian.env import EnvConfig


def _targets(kind, a):
    """The targets after the actuators' clamp (ctrllimited in the model)."""
    m = H.model()
    assert m.actuator_ctrllimited.all()
    lo, hi = m.actuator_ctrlrange.T
    off, scale = H.pd_action_map(kind, lo, hi)
    return np.clip(off + scale * np.clip(a, -1, 1), lo, hi), lo, hi


@pytest.mark.parametrize("kind", H.PD_ACTION_MAPS)
def test_extreme_actions_reach_both_limits(kind):
    n = H.model().nu
    t_lo, lo, hi = _targets(kind, -np.ones(n))
    t_hi, _, _ = _targets(kind, np.ones(n))
    np.testing.assert_allclose(t_lo, lo, atol=1e-6)
    np.testing.assert_allclose(t_hi, hi, atol=1e-6)


def test_zero_action_is_the_middle_or_the_neutral_pose():
    n = H.model().nu
    mid, lo, hi = _targets("range", np.zeros(n))
    np.testing.assert_allclose(mid, (lo + hi) / 2, atol=1e-6)
    pose, _, _ = _targets("pose", np.zeros(n))
    np.testing.assert_allclose(pose, H.NEUTRAL_POSE, atol=1e-6)
    # the range middle holds the right arm ~67 degrees out; the neutral pose lets it hang
    j = H.JOINT_NAMES.index("right_shoulder_x")
    assert mid[j] < -1.1 and -0.5 < pose[j] < -0.2


def test_neutral_pose_is_mirror_symmetric_and_inside_the_ranges():
    lo, hi = H.model().actuator_ctrlrange.T
    q = H.NEUTRAL_POSE
    np.testing.assert_allclose(q[H.MIRROR_JOINT_PERM] * H.MIRROR_JOINT_SIGN, q, atol=1e-7)
    assert np.all(q >= lo) and np.all(q <= hi)


def test_neutral_pose_is_near_the_clips_mean_pose():
    from chatdyn.pedestrian.motion.library import load_default_library

    lib = load_default_library()
    mean = lib.qpos[:, 7:].mean(0)
    assert np.abs(mean - H.NEUTRAL_POSE).max() < 0.25, dict(zip(H.JOINT_NAMES, np.round(mean - H.NEUTRAL_POSE, 2)))


def test_unknown_map_is_a_clear_error():
    lo, hi = H.model().actuator_ctrlrange.T
    with pytest.raises(ValueError, match="unknown kind 'middle'"):
        H.pd_action_map("middle", lo, hi)


def test_both_backends_and_exported_configs_carry_the_map():
    from chatdyn.pedestrian.env import PedestrianEnv
    from chatdyn.pedestrian.executor import _env_config_from
    from chatdyn.pedestrian.motion.library import load_default_library
    from chatdyn.pedestrian.native import native_env

    pose = dataclasses.replace(EnvConfig(), pd_offset="pose")
    np.testing.assert_allclose(native_env(pose).act_mid, H.NEUTRAL_POSE, atol=1e-6)
    lib = load_default_library(clips=("motions/isaaclab_amp/humanoid_walk.npz",))
    np.testing.assert_allclose(np.asarray(PedestrianEnv(lib, pose)._act_mid), H.NEUTRAL_POSE, atol=1e-6)
    with pytest.raises(ValueError, match="EnvConfig.pd_offset: .*unknown kind 'zero'"):
        PedestrianEnv(lib, dataclasses.replace(EnvConfig(), pd_offset="zero"))
    # weight files written before the option existed have no such field: they were trained on "range"
    assert _env_config_from({"env": {"max_deviation": 3.0}}).pd_offset == "range"
    assert _env_config_from({"env": {"pd_offset": "pose"}}).pd_offset == "pose"
    # JSON gives lists; the config is hashed (compiled rollouts are cached by it), so they come back as tuples
    scaled = _env_config_from({"env": {"clip_time_scales": [0.8, 1.25]}})
    assert scaled.clip_time_scales == (0.8, 1.25) and hash(scaled)

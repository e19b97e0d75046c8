"""Motion library: loaders reproduce the shared clips, conversions, mirroring, resampling, sampling."""

import pickle
import sys
from pathlib import Path

import numpy as np
import pytest

from chatdyn.map import data_dir
from chatdyn.pedestrian import humanoid as H
from chatdyn.pedestrian.motion import format as F
from chatdyn.pedestrian.motion.bvh import load_bvh_retargeted, parse_bvh
from chatdyn.pedestrian.motion.library import build_library
from chatdyn.pedestrian.motion.loaders import load_deepmimic, load_isaaclab_npz, load_motion_file

D = data_dir() / "motions"
pytestmark = pytest.mark.skipif(not D.exists(), reason="shared motion data not present")
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "train"))


@pytest.fixture(scope="module")
def walk():
    return load_isaaclab_npz(D / "isaaclab_amp/humanoid_walk.npz")


@pytest.mark.parametrize("clip", ["humanoid_walk", "humanoid_dance"])
def test_isaaclab_fk_reproduces_body_positions(clip):
    m = load_isaaclab_npz(D / f"isaaclab_amp/{clip}.npz")
    ref = np.load(D / f"isaaclab_amp/{clip}.npz")["body_positions"]
    assert m.fps == 60 and m.joint_pos.shape == (ref.shape[0], 28)
    assert np.abs(m.body_pos - ref).max() < 1e-3  # < 1 mm: the exp-map pitfall gives 15-37 cm


def test_exp_map_is_not_mujoco_convention():
    # the raw dof_positions (exp maps) put the hands centimetres away: that is why we convert
    z = np.load(D / "isaaclab_amp/humanoid_dance.npz")
    qpos = np.concatenate([z["body_positions"][:, 0], z["body_rotations"][:, 0], z["dof_positions"]], 1)
    pos, _ = F.forward_kinematics(qpos)
    assert np.abs(pos - z["body_positions"]).max() > 0.05


def test_deepmimic_walk_is_upright_and_forward():
    m = load_deepmimic(D / "deepmimic/humanoid3d_walk.txt")
    assert m.fps == 30 and m.num_frames == 39
    feet = m.body_pos[:, [11, 14], 2]
    assert 0.04 < np.percentile(feet, 10) < 0.07  # ankles 5-6 cm up in stance
    assert 1.25 < m.body_pos[:, 2, 2].mean() < 1.4  # head height
    speed = np.linalg.norm(m.root_lin_vel[:, :2], axis=1).mean()
    assert 0.85 < speed < 1.1
    assert np.all(m.joint_pos[:, H.JOINT_NAMES.index("right_knee")] > -0.05)  # knees bend forward


def test_mirror_reflects_bodies_and_swaps_sides(walk):
    mm = F.mirror(walk)
    reflected = walk.body_pos[:, H.MIRROR_BODY_PERM] * np.array([1, -1, 1])
    assert np.abs(mm.body_pos - reflected).max() < 1e-6
    assert np.abs(F.mirror(mm).joint_pos - walk.joint_pos).max() < 1e-9


def test_resample_to_30hz_keeps_poses(walk):
    r = F.resample(walk, 30.0)
    assert r.fps == 30 and r.num_frames == 77
    # every other 60 Hz frame is a 30 Hz frame
    assert np.abs(r.body_pos - walk.body_pos[::2][: r.num_frames]).max() < 1e-6
    v60 = np.linalg.norm(walk.root_lin_vel[:, :2], axis=1).mean()
    v30 = np.linalg.norm(r.root_lin_vel[:, :2], axis=1).mean()
    assert abs(v60 - v30) < 0.05


def test_velocities_match_motion(walk):
    step = (walk.root_pos[-1] - walk.root_pos[0]) / walk.duration
    assert np.allclose(walk.root_lin_vel.mean(0)[:2], step[:2], atol=0.05)
    assert walk.qvel.shape == (walk.num_frames, 34)


def test_save_load_roundtrip(tmp_path, walk):
    p = F.save_motion(walk, tmp_path / "w.npz")
    back = F.load_motion(p)
    assert back.name == walk.name and back.license == walk.license
    assert np.abs(back.body_pos - walk.body_pos).max() < 1e-6
    with pytest.raises(F.MotionError, match="not a chatdyn motion"):
        np.savez(tmp_path / "bad.npz", x=np.zeros(3))
        F.load_motion(tmp_path / "bad.npz")


def test_bvh_retarget_wave_raises_right_hand():
    m = load_bvh_retargeted(D / "noncommercial/bandai_namco/dataset-2/dataset-2_wave-right-hand_normal_001.bvh")
    assert "NC" in m.license  # non-commercial provenance is carried along
    assert m.fps == 30
    head = m.body_pos[:, 2, 2].max()
    assert m.body_pos[:, 5, 2].max() > head  # right hand above the head
    assert m.body_pos[:, 8, 2].max() < 1.0  # left hand stays low
    lo, hi = H.joint_limits()
    assert np.all(m.joint_pos >= lo - 1e-9) and np.all(m.joint_pos <= hi + 1e-9)
    with pytest.raises(F.MotionError, match="non-commercial"):
        build_library([m])


def test_bvh_retarget_walk_faces_travel_direction():
    from scipy.spatial.transform import Rotation

    m = load_bvh_retargeted(D / "noncommercial/bandai_namco/dataset-2/dataset-2_walk_normal_001.bvh")
    fwd = Rotation.from_quat(F.wxyz_to_xyzw(m.root_quat)).apply([1.0, 0, 0])[:, :2]
    v = m.root_lin_vel[:, :2]
    cos = np.sum(fwd * v, 1) / (np.linalg.norm(fwd, axis=1) * np.linalg.norm(v, axis=1) + 1e-9)
    assert np.median(cos) > 0.9
    assert 0.04 < np.percentile(m.body_pos[:, [11, 14], 2], 10) < 0.08


def test_bvh_errors():
    with pytest.raises(F.MotionError, match="not a BVH"):
        parse_bvh("hello world")
    with pytest.raises(F.MotionError, match="motion values"):
        parse_bvh("HIERARCHY ROOT a { OFFSET 0 0 0 CHANNELS 3 Xposition Yposition Zposition } "
                  "MOTION Frames: 2 Frame Time: 0.1 1 2 3")


def test_npy_is_refused_at_run_time_and_converter_blocks_code(tmp_path):
    with pytest.raises(F.MotionError, match="convert_ige_npy"):
        load_motion_file(D / "ige_amp/amp_humanoid_walk.npy")
    import convert_ige_npy

    m = convert_ige_npy.convert(D / "ige_amp/amp_humanoid_walk.npy")
    ref = np.load(D / "isaaclab_amp/humanoid_walk.npz")["body_positions"]
    assert np.abs(m.body_pos - ref).max() < 1e-3

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    bad = tmp_path / "evil.npy"
    np.save(bad, np.array(Evil(), dtype=object), allow_pickle=True)
    with pytest.raises(pickle.UnpicklingError, match="refusing"):
        convert_ige_npy.read_poselib_npy(bad)


def test_library_windows_stay_inside_clips(walk):
    lib = build_library([walk, load_deepmimic(D / "deepmimic/humanoid3d_walk.txt")], fps=30.0)
    assert len(lib.names) == 4 and lib.fps == 30  # two clips + mirrors
    starts = lib.window_starts(3)
    assert np.all(lib.clip_id[starts] == lib.clip_id[starts + 2])
    assert lib.next_valid.sum() == lib.num_frames - 4
    assert lib.qpos.shape == (lib.num_frames, 35) and lib.qvel.shape == (lib.num_frames, 34)


def test_library_clips_are_grounded(walk):
    from chatdyn.pedestrian.motion.library import lowest_geom_z

    raw = F.resample(walk, 30.0)
    assert np.median(lowest_geom_z(raw.qpos)) < -0.01  # the IsaacLab walk stands inside the floor
    lib = build_library([walk], fps=30.0)
    low = lowest_geom_z(lib.qpos)
    assert abs(np.percentile(low, 10)) < 1e-3 and np.median(low) > -0.005  # mirrors included
    np.testing.assert_allclose(lib.body_pos[:, 0], lib.qpos[:, :3], atol=1e-6)  # bodies moved with the root
    ungrounded = build_library([walk], fps=30.0, grounded=False)
    np.testing.assert_allclose(ungrounded.qpos[: raw.num_frames], raw.qpos, atol=1e-6)


def test_time_scaled_clips_fill_the_speeds_between_walk_and_run(walk):
    fast = F.time_scaled(walk, 1.25)
    assert fast.name == "humanoid_walk_x1.25" and fast.license == walk.license
    assert abs(fast.duration - walk.duration / 1.25) < 1e-9
    np.testing.assert_allclose(fast.root_lin_vel, 1.25 * walk.root_lin_vel, rtol=1e-6, atol=1e-9)  # same poses
    np.testing.assert_allclose(fast.joint_pos, walk.joint_pos)
    assert F.time_scaled(walk, 1.0) is walk
    with pytest.raises(F.MotionError, match="time scale 3 outside"):
        F.time_scaled(walk, 3.0)
    lib = build_library([walk], fps=30.0, time_scales=(0.8, 1.25))
    assert lib.names == ("humanoid_walk", "humanoid_walk_mirror", "humanoid_walk_x0.8", "humanoid_walk_x0.8_mirror",
                         "humanoid_walk_x1.25", "humanoid_walk_x1.25_mirror")
    speed = np.linalg.norm(lib.qvel[:, :2], axis=1)
    mean = [speed[lib.clip_id == i].mean() for i in (0, 2, 4)]
    np.testing.assert_allclose(mean[1:], [0.8 * mean[0], 1.25 * mean[0]], rtol=0.03)
    # more frames when slower: 30 Hz resampling of a longer playback
    assert lib.clip_len[2] > lib.clip_len[0] > lib.clip_len[4]

"""Our motion format: root pose + MuJoCo hinge angles, with body positions from MuJoCo FK.

Every loader ends in `from_qpos`, so body positions and velocities always come from our own model:
what the discriminator sees for clips and for the simulation is computed the same way.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from chatdyn.errors import ChatDynError
from chatdyn.pedestrian import humanoid as H


class MotionError(ChatDynError):
    """A motion clip that cannot be read or converted."""


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


@dataclass(frozen=True)
class Motion:
    name: str
    fps: float
    root_pos: np.ndarray  # (T, 3) pelvis, world metres, z up
    root_quat: np.ndarray  # (T, 4) wxyz, world
    joint_pos: np.ndarray  # (T, 28) radians, MuJoCo hinge order/convention (humanoid.JOINT_NAMES)
    body_pos: np.ndarray  # (T, 15, 3) world, from MuJoCo forward kinematics
    body_quat: np.ndarray  # (T, 15, 4) wxyz, world
    root_lin_vel: np.ndarray  # (T, 3) world
    root_ang_vel: np.ndarray  # (T, 3) world
    joint_vel: np.ndarray  # (T, 28)
    body_lin_vel: np.ndarray  # (T, 15, 3) world
    source: str = ""
    license: str = ""  # e.g. "BSD-3", "MIT", "CC BY-NC 4.0": carried into anything derived

    @property
    def num_frames(self) -> int:
        return int(self.root_pos.shape[0])

    @property
    def duration(self) -> float:
        return (self.num_frames - 1) / self.fps

    @property
    def qpos(self) -> np.ndarray:
        return np.concatenate([self.root_pos, self.root_quat, self.joint_pos], axis=-1)

    @property
    def qvel(self) -> np.ndarray:
        """MuJoCo qvel: free-joint linear velocity in world, angular velocity in the pelvis frame."""
        rot = Rotation.from_quat(wxyz_to_xyzw(self.root_quat))
        ang_local = rot.inv().apply(self.root_ang_vel)
        return np.concatenate([self.root_lin_vel, ang_local, self.joint_vel], axis=-1)


def forward_kinematics(qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body positions (T, 15, 3) and world quaternions (T, 15, 4, wxyz) of qpos (T, 35), by mj_kinematics."""
    import mujoco

    m = H.model()
    d = mujoco.MjData(m)
    qpos = np.asarray(qpos, np.float64)
    pos = np.empty((qpos.shape[0], H.NUM_BODIES, 3))
    quat = np.empty((qpos.shape[0], H.NUM_BODIES, 4))
    for t in range(qpos.shape[0]):
        d.qpos[:] = qpos[t]
        mujoco.mj_kinematics(m, d)
        pos[t] = d.xpos[1:]
        quat[t] = d.xquat[1:]
    return pos, quat


def _diff(x: np.ndarray, fps: float) -> np.ndarray:
    if x.shape[0] < 2:
        return np.zeros_like(x)
    return np.gradient(x, 1.0 / fps, axis=0)


def angular_velocity(quat_wxyz: np.ndarray, fps: float) -> np.ndarray:
    """World angular velocity (T, 3) of a rotation sequence, by central differences on SO(3)."""
    n = quat_wxyz.shape[0]
    if n < 2:
        return np.zeros((n, 3))
    rot = Rotation.from_quat(wxyz_to_xyzw(quat_wxyz))
    fwd = (rot[1:] * rot[:-1].inv()).as_rotvec() * fps  # (T-1, 3), between frames
    w = np.empty((n, 3))
    w[0], w[-1] = fwd[0], fwd[-1]
    w[1:-1] = 0.5 * (fwd[1:] + fwd[:-1])
    return w


def from_qpos(name: str, fps: float, qpos: np.ndarray, source: str = "", license: str = "") -> Motion:
    """Build a Motion from qpos (T, 35): FK and finite-difference velocities."""
    qpos = np.asarray(qpos, np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != 7 + H.NUM_JOINTS:
        raise MotionError(f"{source or name}: qpos must have shape (T, {7 + H.NUM_JOINTS}), got {qpos.shape}")
    if not np.isfinite(qpos).all():
        raise MotionError(f"{source or name}: non-finite joint values")
    quat = qpos[:, 3:7] / np.linalg.norm(qpos[:, 3:7], axis=-1, keepdims=True)
    # keep quaternions on one hemisphere so interpolation and differences stay smooth
    for t in range(1, quat.shape[0]):
        if np.dot(quat[t], quat[t - 1]) < 0:
            quat[t] = -quat[t]
    qpos = np.concatenate([qpos[:, :3], quat, qpos[:, 7:]], axis=1)
    body_pos, body_quat = forward_kinematics(qpos)
    return Motion(
        name=name, fps=float(fps), root_pos=qpos[:, :3], root_quat=quat, joint_pos=qpos[:, 7:],
        body_pos=body_pos, body_quat=body_quat, root_lin_vel=_diff(qpos[:, :3], fps),
        root_ang_vel=angular_velocity(quat, fps), joint_vel=_diff(qpos[:, 7:], fps),
        body_lin_vel=_diff(body_pos, fps), source=source, license=license)


def resample(motion: Motion, fps: float = 30.0) -> Motion:
    """Resample to `fps`: root position and hinges linearly, root rotation by slerp; FK again."""
    if motion.num_frames < 2 or abs(motion.fps - fps) < 1e-9:
        return motion if abs(motion.fps - fps) < 1e-9 else dataclasses.replace(motion, fps=float(fps))
    from scipy.spatial.transform import Slerp

    t_src = np.arange(motion.num_frames) / motion.fps
    n_new = int(np.floor(motion.duration * fps + 1e-6)) + 1
    t_new = np.arange(n_new) / fps
    lin = lambda x: np.stack([np.interp(t_new, t_src, x[:, i]) for i in range(x.shape[1])], axis=1)  # noqa: E731
    slerp = Slerp(t_src, Rotation.from_quat(wxyz_to_xyzw(motion.root_quat)))
    quat = xyzw_to_wxyz(slerp(t_new).as_quat())
    qpos = np.concatenate([lin(motion.root_pos), quat, lin(motion.joint_pos)], axis=1)
    return from_qpos(motion.name, fps, qpos, motion.source, motion.license)


def time_scaled(motion: Motion, factor: float) -> Motion:
    """The clip played `factor` times as fast (root speed and cadence times factor, stride kept), velocities
    differenced anew; a training augmentation that fills the speeds between a library's walks and runs."""
    factor = float(factor)
    if not 0.5 <= factor <= 2.0:
        raise MotionError(f"{motion.source or motion.name}: time scale {factor:g} outside [0.5, 2] "
                          "(a clip played that far off its speed is no longer human-like)")
    if factor == 1.0:
        return motion
    return from_qpos(f"{motion.name}_x{factor:g}", motion.fps * factor, motion.qpos, motion.source, motion.license)


def mirror(motion: Motion) -> Motion:
    """Reflect through the x-z plane (y -> -y), swapping left and right."""
    root_pos = motion.root_pos * np.array([1.0, -1.0, 1.0])
    w, x, y, z = np.moveaxis(motion.root_quat, -1, 0)
    root_quat = np.stack([w, -x, y, -z], axis=-1)
    joints = motion.joint_pos[:, H.MIRROR_JOINT_PERM] * H.MIRROR_JOINT_SIGN
    qpos = np.concatenate([root_pos, root_quat, joints], axis=1)
    return from_qpos(motion.name + "_mirror", motion.fps, qpos, motion.source, motion.license)


def clip_to_limits(joint_pos: np.ndarray) -> np.ndarray:
    lo, hi = H.joint_limits()
    return np.clip(joint_pos, lo, hi)


_ARRAYS = ("root_pos", "root_quat", "joint_pos", "body_pos", "body_quat", "root_lin_vel", "root_ang_vel",
           "joint_vel", "body_lin_vel")


def save_motion(motion: Motion, path: str | Path) -> Path:
    """Plain .npz (no pickle); loads back with `load_motion`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, format=np.array("chatdyn-motion-1"), name=np.array(motion.name),
                        fps=np.array(motion.fps), source=np.array(motion.source), license=np.array(motion.license),
                        joint_names=np.array(H.JOINT_NAMES), body_names=np.array(H.BODY_NAMES),
                        **{k: np.asarray(getattr(motion, k), np.float32) for k in _ARRAYS})
    return path


def load_motion(path: str | Path) -> Motion:
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if "format" not in z.files or str(z["format"]) != "chatdyn-motion-1":
                raise MotionError(f"{path}: not a chatdyn motion file (no format tag)")
            if tuple(z["joint_names"]) != H.JOINT_NAMES:
                raise MotionError(f"{path}: joint order differs from our humanoid's")
            return Motion(name=str(z["name"]), fps=float(z["fps"]), source=str(z["source"]),
                          license=str(z["license"]), **{k: z[k].astype(np.float64) for k in _ARRAYS})
    except (OSError, ValueError, KeyError) as e:
        raise MotionError(f"{path}: cannot read motion ({e})") from None

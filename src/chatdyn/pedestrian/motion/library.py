"""MotionLibrary: clips at one control rate, stacked into flat arrays for jit-friendly sampling."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from chatdyn.pedestrian.motion.format import Motion, MotionError, mirror, resample, time_scaled

# Permissive clips of walking, running, turning, stopping and getting up (SOURCES.md B2/B3).
DEFAULT_CLIPS = (
    "motions/isaaclab_amp/humanoid_walk.npz",
    "motions/isaaclab_amp/humanoid_run.npz",
    "motions/deepmimic/humanoid3d_walk.txt",
    "motions/deepmimic/humanoid3d_jog.txt",
    "motions/deepmimic/humanoid3d_run.txt",
    "motions/deepmimic/long/humanoid3d_long_walk1.txt",
    "motions/deepmimic/long/humanoid3d_long_walk2.txt",
    "motions/deepmimic/long/humanoid3d_long_walk3.txt",
)
GETUP_CLIPS = ("motions/deepmimic/humanoid3d_getup_faceup.txt", "motions/deepmimic/humanoid3d_getup_facedown.txt")


@dataclass(frozen=True)
class MotionLibrary:
    """All frames of all clips, concatenated. Frame i and i+1 belong to one clip iff next_valid[i]."""

    fps: float
    names: tuple[str, ...]
    licenses: tuple[str, ...]
    clip_start: np.ndarray  # (C,)
    clip_len: np.ndarray  # (C,)
    qpos: np.ndarray  # (N, 35)
    qvel: np.ndarray  # (N, 34)
    body_pos: np.ndarray  # (N, 15, 3)
    clip_id: np.ndarray  # (N,)
    next_valid: np.ndarray  # (N,) bool

    @property
    def num_frames(self) -> int:
        return int(self.qpos.shape[0])

    def window_starts(self, window: int) -> np.ndarray:
        """Frame indices i such that frames i..i+window-1 lie in one clip (for AMP windows)."""
        ok = []
        for s, n in zip(self.clip_start, self.clip_len):
            ok.extend(range(int(s), int(s + n - window + 1)))
        return np.asarray(ok, np.int32)


SAMPLING = ("frame", "clip", "mixed")


def sampling_weights(clip_of: np.ndarray, mode: str) -> np.ndarray:
    """Probabilities of items (frames or window starts) that belong to clips `clip_of`: "frame" =
    every item alike, "clip" = every clip alike and items uniform within it (AMP's equal motion weights),
    "mixed" = half of each ("clip" halved the lag on fast paths and cost slow walks some style)."""
    if mode not in SAMPLING:
        raise ValueError(f"sampling must be one of {SAMPLING}, not {mode!r}")
    clip_of = np.asarray(clip_of)
    if mode == "frame":
        return np.full(len(clip_of), 1.0 / len(clip_of))
    per_clip = np.bincount(clip_of)
    w = 1.0 / per_clip[clip_of]
    w = w / w.sum()
    return 0.5 * w + 0.5 / len(clip_of) if mode == "mixed" else w


def lowest_geom_z(qpos: np.ndarray) -> np.ndarray:
    """Per frame, the lowest point of any body geom of our model (T,), by mj_kinematics."""
    import mujoco

    from chatdyn.pedestrian import humanoid as H

    m = H.model()
    d = mujoco.MjData(m)
    body = np.arange(m.ngeom) != 0  # geom 0 is the floor
    out = np.empty(qpos.shape[0])
    for t in range(qpos.shape[0]):
        d.qpos[:] = qpos[t]
        mujoco.mj_kinematics(m, d)
        rz = np.abs(d.geom_xmat.reshape(-1, 3, 3)[:, 2, :])
        z, size, kind = d.geom_xpos[:, 2], m.geom_size, m.geom_type
        low = np.where(kind == mujoco.mjtGeom.mjGEOM_SPHERE, z - size[:, 0],
                       np.where(kind == mujoco.mjtGeom.mjGEOM_CAPSULE, z - size[:, 0] - rz[:, 2] * size[:, 1],
                                z - np.sum(rz * size, axis=1)))
        out[t] = low[body].min()
    return out


def ground(motion: Motion, percentile: float = 10.0) -> Motion:
    """Shift a clip vertically so its feet meet our floor: the `percentile` of the per-frame lowest
    geom point goes to z = 0 (the IsaacLab clips otherwise stand 2-5 cm inside it, which the
    simulation cannot reproduce and the discriminator would see in the root height)."""
    dz = -float(np.percentile(lowest_geom_z(motion.qpos), percentile))
    shift = np.array([0.0, 0.0, dz])
    return dataclasses.replace(motion, root_pos=motion.root_pos + shift, body_pos=motion.body_pos + shift)


def build_library(motions: list[Motion], fps: float = 30.0, add_mirrors: bool = True,
                  allow_noncommercial: bool = False, grounded: bool = True,
                  time_scales: tuple[float, ...] = ()) -> MotionLibrary:
    """The clips resampled to `fps` and grounded, each followed by its mirror; with `time_scales`, each clip also
    played at those speeds (format.time_scaled), as clips of their own (with mirrors) after it."""
    for m in motions:
        if "NC" in m.license and not allow_noncommercial:
            raise MotionError(f"{m.source or m.name}: licence {m.license!r} is non-commercial; "
                              "pass allow_noncommercial=True only for research runs, never for shipped weights")
    played = [time_scaled(m, s) for m in motions for s in (1.0, *time_scales)]
    clips = []
    for m in played:
        m = resample(m, fps)
        if grounded:
            m = ground(m)
        if m.num_frames < 2:
            raise MotionError(f"{m.source or m.name}: fewer than 2 frames at {fps} fps")
        clips.append(m)
        if add_mirrors:
            clips.append(mirror(m))
    lens = np.array([c.num_frames for c in clips])
    starts = np.concatenate([[0], np.cumsum(lens)[:-1]])
    clip_id = np.concatenate([np.full(n, i) for i, n in enumerate(lens)])
    nxt = np.ones(int(lens.sum()), bool)
    nxt[starts + lens - 1] = False
    return MotionLibrary(
        fps=fps, names=tuple(c.name for c in clips), licenses=tuple(c.license for c in clips),
        clip_start=starts.astype(np.int32), clip_len=lens.astype(np.int32),
        qpos=np.concatenate([c.qpos for c in clips]).astype(np.float32),
        qvel=np.concatenate([c.qvel for c in clips]).astype(np.float32),
        body_pos=np.concatenate([c.body_pos for c in clips]).astype(np.float32),
        clip_id=clip_id.astype(np.int32), next_valid=nxt)


def load_default_library(data_dir: Path | None = None, fps: float = 30.0, clips=DEFAULT_CLIPS,
                         add_mirrors: bool = True, time_scales: tuple[float, ...] = ()) -> MotionLibrary:
    import os

    from chatdyn.pedestrian.motion.loaders import load_motion_file

    if data_dir is None and os.environ.get("CHATDYN_DATA"):
        data_dir = Path(os.environ["CHATDYN_DATA"])  # without importing the map layer (shapely)
    if data_dir is None:
        from chatdyn.map import data_dir as shared_data_dir

        data_dir = shared_data_dir()
    root = Path(data_dir)
    return build_library([load_motion_file(root / c) for c in clips], fps=fps, add_mirrors=add_mirrors,
                         time_scales=tuple(time_scales))

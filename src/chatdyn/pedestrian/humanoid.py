"""Facts about our humanoid (assets/humanoid.xml): names, orders, joint groups, the MuJoCo model."""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

import numpy as np

MODEL_PATH = Path(__file__).parent / "assets" / "humanoid.xml"

BODY_NAMES = ("pelvis", "torso", "head", "right_upper_arm", "right_lower_arm", "right_hand",
              "left_upper_arm", "left_lower_arm", "left_hand", "right_thigh", "right_shin", "right_foot",
              "left_thigh", "left_shin", "left_foot")
BODY_PARENTS = (-1, 0, 1, 1, 3, 4, 1, 6, 7, 0, 9, 10, 0, 12, 13)

# One entry per body after the pelvis: (body index, its hinge names in qpos order).
BALL = "xyz"
JOINT_GROUPS = (
    (1, ("abdomen_x", "abdomen_y", "abdomen_z")),
    (2, ("neck_x", "neck_y", "neck_z")),
    (3, ("right_shoulder_x", "right_shoulder_y", "right_shoulder_z")),
    (4, ("right_elbow",)),
    (6, ("left_shoulder_x", "left_shoulder_y", "left_shoulder_z")),
    (7, ("left_elbow",)),
    (9, ("right_hip_x", "right_hip_y", "right_hip_z")),
    (10, ("right_knee",)),
    (11, ("right_ankle_x", "right_ankle_y", "right_ankle_z")),
    (12, ("left_hip_x", "left_hip_y", "left_hip_z")),
    (13, ("left_knee",)),
    (14, ("left_ankle_x", "left_ankle_y", "left_ankle_z")),
)
JOINT_NAMES = tuple(n for _, names in JOINT_GROUPS for n in names)
NUM_BODIES, NUM_JOINTS = len(BODY_NAMES), len(JOINT_NAMES)
KEY_BODIES = ("head", "right_hand", "left_hand", "right_foot", "left_foot")
KEY_BODY_IDS = tuple(BODY_NAMES.index(n) for n in KEY_BODIES)


def _mirror_name(name: str) -> str:
    if name.startswith("right_"):
        return "left_" + name[6:]
    if name.startswith("left_"):
        return "right_" + name[5:]
    return name


# Reflection y -> -y: left/right swap; hinges about x and z change sign, hinges about y keep it.
MIRROR_BODY_PERM = np.array([BODY_NAMES.index(_mirror_name(n)) for n in BODY_NAMES])
MIRROR_JOINT_PERM = np.array([JOINT_NAMES.index(_mirror_name(n)) for n in JOINT_NAMES])
MIRROR_JOINT_SIGN = np.array([1.0 if n.endswith(("_y", "_elbow", "_knee")) else -1.0 for n in JOINT_NAMES])


@lru_cache(maxsize=1)
def model():
    """The compiled MuJoCo model (cached; treat as read-only)."""
    import mujoco

    m = mujoco.MjModel.from_xml_path(str(MODEL_PATH))
    names = tuple(m.body(i).name for i in range(1, m.nbody))
    assert names == BODY_NAMES, names
    assert tuple(m.joint(i).name for i in range(1, m.njnt)) == JOINT_NAMES
    return m


# A relaxed standing pose (radians; unnamed hinges 0): about the mean hinge angles of the permissive
# walk/run clips (frame- and clip-weighted means, rounded; left/right mirrored). `pd_action_map("pose")`
# centres the PD action space here. The joint ranges' middles (the "range" map, AMP's convention) hold
# the arms ~70 degrees out and the elbows bent 80 degrees at action 0, and a policy trained from there
# kept much of that (its hands 18 cm higher than the clips'; the discriminator's main tell).
_NEUTRAL = {"abdomen_y": 0.05, "right_shoulder_x": -0.35, "right_shoulder_z": 0.3, "right_elbow": -0.7,
            "right_hip_y": -0.25, "right_hip_z": -0.07, "right_knee": 0.55}
NEUTRAL_POSE = np.array([_NEUTRAL.get(n, MIRROR_JOINT_SIGN[MIRROR_JOINT_PERM[i]] * _NEUTRAL.get(_mirror_name(n), 0.0))
                         for i, n in enumerate(JOINT_NAMES)], np.float32)
PD_ACTION_MAPS = ("range", "pose")


def pd_action_map(kind: str, ctrl_lo: np.ndarray, ctrl_hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(offset, scale), float32, of the PD targets `offset + scale * clip(a, -1, 1)`; the actuators are
    ctrllimited, so C MuJoCo and MJX clamp the targets into the joint ranges.

    "range": the middle of every joint range, half its width (a = -1..1 spans the range exactly).
    "pose": NEUTRAL_POSE, scaled by its larger distance to a limit (the whole range stays reachable;
    targets past the nearer limit are clamped)."""
    lo, hi = np.asarray(ctrl_lo, np.float64), np.asarray(ctrl_hi, np.float64)
    if kind == "range":
        off, scale = (lo + hi) / 2, (hi - lo) / 2
    elif kind == "pose":
        off = np.clip(NEUTRAL_POSE.astype(np.float64), lo, hi)
        scale = np.maximum(hi - off, off - lo)
    else:
        raise ValueError(f"pd_action_map: unknown kind {kind!r} (one of {', '.join(PD_ACTION_MAPS)})")
    return off.astype(np.float32), scale.astype(np.float32)


def joint_limits() -> tuple[np.ndarray, np.ndarray]:
    m = model()
    return m.jnt_range[1:, 0].copy(), m.jnt_range[1:, 1].copy()

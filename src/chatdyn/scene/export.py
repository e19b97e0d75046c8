"""Scene files: scene.json (+ scene.npz), one BVH per pedestrian, vehicles.csv and map.json.

Everything is in the map frame: x east, y north, z up, metres, seconds, radians (heading CCW from
+x), quaternions w, x, y, z. The layout of scene.json:

    {"schema": 1, "instruction": "...", "map": "procedural:intersection", "fps": 30.0, "dt": 0.033333,
     "duration": 8.0, "seed": 0, "units": "...",
     "actors": [{"id": "car_0", "name": "car", "kind": "vehicle", "movement": "turn_left",
                 "behavior": "", "length": 4.5, "width": 1.8, "height": 1.5, "executed": true, "fps": 10.0,
                 "frames": {"t": [...], "x": [...], "y": [...], "heading": [...], "speed": [...], ...}},
                {"id": "ped_0", "kind": "pedestrian", ..., "fps": 30.0, "bodies": [15 names],
                 "body_parents": [...], "body_pos": [frames x 15 x 3], "body_rot": [frames x 15 x 4]}],
     "interactions": [...], "notes": [...],
     "plan": {the ScenePlan without executed frames}}

Actors keep their own rates (vehicles 10 Hz, simulated pedestrians 30 Hz): each actor's "fps" is the
rate of its own frames' "t" (`frame_rate`), and the scene's "fps" (and "dt" = 1 / fps) is the highest
of them, whatever the actor order; 1 / plan dt when no actor has two frames. Time is shared: t = 0 is
the same instant for everyone, so sample actors at a common time by interpolating on their own "t".
An actor the executors did not run keeps its planned trajectory as frames and "executed": false.
scene.npz holds the same per-frame arrays (plain arrays, no pickle) under `a{i}_{key}` with the
actor order in `actor_ids`, the scene rate in `fps` and each actor's in `a{i}_fps`.

BVH: one file per pedestrian, units METRES, Y up (BVH convention; the map's z becomes Y and the
map's y becomes -Z, so Blender's default import "Forward -Z, Up Y" puts it back in the map frame).
Joint names are the body names; the rest pose is our humanoid's (all body frames aligned with the
world), bone offsets are measured from the body positions in the parent's frame, and the rotation
channels are the local rotations R_parent^-1 R_child as intrinsic Z, X, Y Euler angles in degrees.
A pedestrian without bodies gets a one-joint BVH (the pelvis carried along its track).
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np
import orjson
from scipy.spatial.transform import Rotation

from ..errors import ChatDynError
from ..schema import SCHEMA_VERSION, TRAJ_KEYS, ActorPlan, ScenePlan, Trajectory, save_json

# The AMP humanoid's bodies (same order as chatdyn.pedestrian.humanoid; a test checks they agree).
BODY_NAMES = ("pelvis", "torso", "head", "right_upper_arm", "right_lower_arm", "right_hand",
              "left_upper_arm", "left_lower_arm", "left_hand", "right_thigh", "right_shin", "right_foot",
              "left_thigh", "left_shin", "left_foot")
BODY_PARENTS = (-1, 0, 1, 1, 3, 4, 1, 6, 7, 0, 9, 10, 0, 12, 13)
BODY_KEYS = ("body_pos", "body_rot")
PELVIS_HEIGHT = 0.95  # m, pelvis of a pedestrian that has no bodies (one-joint BVH)
UNITS = "map frame: x east, y north, z up; metres, seconds, radians (heading CCW from +x); quaternions wxyz"

# Map frame (z up) -> BVH frame (Y up): (x, y, z) -> (x, z, -y), a proper rotation.
MAP_TO_BVH = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
BVH_EULER = "ZXY"  # channel order Zrotation Xrotation Yrotation (intrinsic, as BVH reads them)

_STEER_KEYS = ("steer", "steering", "delta")
_ACCEL_KEYS = ("accel", "acceleration")
WHEELBASE_FRACTION = 0.6  # wheelbase / length, only when steer must be derived (typical cars: 2.7 / 4.5)


# ---------------------------------------------------------------------------------------------
# scene.json
# ---------------------------------------------------------------------------------------------

def actor_frames(actor: ActorPlan) -> tuple[dict[str, np.ndarray], bool]:
    """The actor's executed frames as float arrays (planned trajectory when none); and whether executed."""
    if actor.frames is None:
        return {k: np.asarray(getattr(actor.trajectory, k), np.float64) for k in TRAJ_KEYS}, False
    if not isinstance(actor.frames, dict):
        raise ChatDynError(f"actor {actor.id}: frames must be an object of arrays, not {type(actor.frames).__name__}")
    missing = [k for k in TRAJ_KEYS if k not in actor.frames]
    if missing:
        raise ChatDynError(f"actor {actor.id}: frames lack {', '.join(missing)}")
    out = {}
    for k, v in actor.frames.items():
        try:
            a = np.asarray(v, np.float64)
        except (TypeError, ValueError):
            raise ChatDynError(f"actor {actor.id}: frames[{k!r}] is not numeric") from None
        out[k] = a
    n = len(out["t"])
    bad = [k for k, a in out.items() if a.ndim < 1 or a.shape[0] != n]
    if bad:
        raise ChatDynError(f"actor {actor.id}: frames {', '.join(bad)} do not have {n} entries like 't'")
    if not all(np.all(np.isfinite(out[k])) for k in TRAJ_KEYS):
        raise ChatDynError(f"actor {actor.id}: frames contain NaN or infinite values")
    return out, True


def actor_bodies(actor: ActorPlan, n_frames: int) -> dict | None:
    """Body names, parents, positions (T, J, 3) and unit quaternions (T, J, 4) of a pedestrian, or None."""
    ex = actor.extra
    if "body_pos" not in ex or ex["body_pos"] is None:
        return None
    names = tuple(str(n) for n in ex.get("bodies", BODY_NAMES))
    parents = tuple(int(p) for p in ex.get("body_parents", BODY_PARENTS if names == BODY_NAMES else ()))
    if len(parents) != len(names):
        raise ChatDynError(f"actor {actor.id}: {len(names)} bodies but {len(parents)} body_parents "
                           "(give 'body_parents' for a skeleton other than the 15 AMP bodies)")
    if parents[0] != -1 or any(not (0 <= p < j) for j, p in enumerate(parents) if j):
        raise ChatDynError(f"actor {actor.id}: body_parents must start with -1 and name earlier bodies")
    pos = np.asarray(ex["body_pos"], np.float64)
    if pos.shape != (n_frames, len(names), 3):
        raise ChatDynError(f"actor {actor.id}: body_pos has shape {pos.shape}, expected ({n_frames}, {len(names)}, 3)")
    rot = ex.get("body_rot")
    if rot is not None:
        rot = np.asarray(rot, np.float64)
        if rot.shape != (n_frames, len(names), 4):
            raise ChatDynError(f"actor {actor.id}: body_rot has shape {rot.shape}, expected ({n_frames}, {len(names)}, 4)")
        norm = np.linalg.norm(rot, axis=-1, keepdims=True)
        if np.any(norm < 1e-6) or not np.all(np.isfinite(rot)):
            raise ChatDynError(f"actor {actor.id}: body_rot holds zero or non-finite quaternions")
        rot = rot / norm
    if not np.all(np.isfinite(pos)):
        raise ChatDynError(f"actor {actor.id}: body_pos contains NaN or infinite values")
    return {"bodies": names, "body_parents": parents, "body_pos": pos, "body_rot": rot}


def frame_rate(t) -> float | None:
    """Frames per second of a time column: its regular step (the median one; gaps and jitter of more
    than a quarter step left out), averaged over those steps so that times rounded to 4 decimals
    (as scene.json stores them) still give 30.0, not 30.03. None for fewer than two distinct times."""
    steps = np.diff(np.asarray(t, np.float64))
    steps = steps[steps > 0]
    if not len(steps):
        return None
    typical = float(np.median(steps))
    regular = steps[np.abs(steps - typical) <= 0.25 * typical]
    if not len(regular):  # no step near the median (e.g. two unlike steps): the median is all there is
        return float(round(1.0 / typical, 6))
    return float(round(len(regular) / float(regular.sum()), 6))


def actor_fps(actor: ActorPlan) -> float | None:
    """The rate of one actor's frames (executed ones, else its plan), None with fewer than two frames."""
    return frame_rate(actor_frames(actor)[0]["t"])


def scene_fps(scene: ScenePlan) -> float:
    """The scene's rate: the highest of its actors' (vehicles run at 10 Hz, simulated pedestrians at
    30 Hz), so every actor's frames fall on or between its ticks; 1 / dt when no actor has two frames."""
    rates = [r for r in (actor_fps(a) for a in scene.actors) if r is not None]
    if rates:
        return max(rates)
    return float(round(1.0 / scene.dt, 6)) if scene.dt > 0 else 10.0


def _plan_dict(scene: ScenePlan) -> dict:
    """The plan as the planner wrote it: no executed frames, no executor arrays."""
    d = scene.to_dict()
    for a, ad in zip(scene.actors, d["actors"]):
        ad.pop("frames", None)
        for k in a.extra:
            ad.pop(k, None)
    return d


def _jsonable(v):
    """Executor extras may be JAX or numpy arrays or scalars: numbers, numeric numpy arrays or lists for JSON."""
    if isinstance(v, (str, bytes, list, dict, tuple, int, float, bool)) or v is None:
        return v
    if hasattr(v, "__array__"):
        a = np.asarray(v)
        if a.ndim == 0:
            return a.item()
        return np.ascontiguousarray(a) if a.dtype.kind in "fiub" else a.tolist()  # orjson writes numeric arrays
    return str(v)


def _round(a, decimals: int) -> np.ndarray:
    """Rounded float64 array; orjson writes numpy arrays directly (lists of Python floats are slow)."""
    return np.ascontiguousarray(np.round(np.asarray(a, np.float64), decimals))


def scene_dict(scene: ScenePlan) -> dict:
    """The scene.json object (see the module docstring)."""
    actors = []
    duration = 0.0
    fps = scene_fps(scene)
    for a in scene.actors:
        frames, executed = actor_frames(a)
        duration = max(duration, float(frames["t"][-1]) if len(frames["t"]) else 0.0)
        entry = {"id": a.id, "name": a.name, "kind": a.kind, "movement": a.movement, "behavior": a.behavior,
                 "length": a.length, "width": a.width, "height": a.height, "executed": executed,
                 "fps": frame_rate(frames["t"]) or fps, "frames": {k: _round(v, 4) for k, v in frames.items()}}
        for k, v in a.extra.items():
            if k not in ("bodies", "body_parents", "fps") + BODY_KEYS:
                entry[k] = _jsonable(v)
        bodies = actor_bodies(a, len(frames["t"])) if a.kind == "pedestrian" or "body_pos" in a.extra else None
        if bodies is not None:
            entry["bodies"] = list(bodies["bodies"])
            entry["body_parents"] = list(bodies["body_parents"])
            entry["body_pos"] = _round(bodies["body_pos"], 4)
            if bodies["body_rot"] is not None:
                entry["body_rot"] = _round(bodies["body_rot"], 5)
        actors.append(entry)
    return {"schema": SCHEMA_VERSION, "instruction": scene.instruction, "map": scene.map, "fps": fps,
            "dt": round(1.0 / fps, 6), "duration": round(duration, 4), "seed": scene.seed, "units": UNITS,
            "actors": actors, "interactions": scene.interactions, "notes": scene.notes, "plan": _plan_dict(scene)}


def read_scene(path: str | Path) -> ScenePlan:
    """Read a scene.json (or the folder holding it) back into a ScenePlan with frames and bodies."""
    path = Path(path)
    if path.is_dir():
        path = path / "scene.json"
    if not path.exists():
        raise ChatDynError(f"{path}: no such scene file (write one with write_scene or `chatdyn generate`)")
    try:
        data = orjson.loads(path.read_bytes())
    except orjson.JSONDecodeError as e:
        raise ChatDynError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(data, dict):
        raise ChatDynError(f"{path}: expected a JSON object")
    missing = [k for k in ("instruction", "map", "actors", "plan") if k not in data]
    if missing:
        raise ChatDynError(f"{path}: not a scene file, missing {', '.join(repr(k) for k in missing)}")
    try:
        scene = ScenePlan.from_dict(data["plan"])
    except ChatDynError as e:
        raise ChatDynError(f"{path}: plan: {e}") from e
    if not isinstance(data["actors"], list):
        raise ChatDynError(f"{path}: 'actors' must be a list")
    by_id = {a.id: a for a in scene.actors}
    # "fps" is derived from the frames' t on every write, so it is not kept as an executor extra.
    skip = {"id", "name", "kind", "movement", "behavior", "length", "width", "height", "executed", "frames", "fps"}
    for i, entry in enumerate(data["actors"]):
        if not isinstance(entry, dict) or "id" not in entry or "frames" not in entry:
            raise ChatDynError(f"{path}: actors[{i}] needs 'id' and 'frames'")
        actor = by_id.get(str(entry["id"]))
        if actor is None:
            raise ChatDynError(f"{path}: actor {entry['id']!r} is not in the plan")
        if not isinstance(entry["frames"], dict):
            raise ChatDynError(f"{path}: actor {actor.id}: 'frames' must be an object")
        if entry.get("executed", True):
            actor.frames = {k: np.asarray(v, np.float64) for k, v in entry["frames"].items()}
        for k, v in entry.items():
            if k in BODY_KEYS:
                actor.extra[k] = np.asarray(v, np.float64)
            elif k not in skip:
                actor.extra[k] = v
        try:
            n = len(actor_frames(actor)[0]["t"])
            if actor.kind == "pedestrian":
                actor_bodies(actor, n)
        except ChatDynError as e:
            raise ChatDynError(f"{path}: {e}") from e
    return scene


# ---------------------------------------------------------------------------------------------
# BVH
# ---------------------------------------------------------------------------------------------

def _quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    shape = q.shape[:-1]
    return Rotation.from_quat(q.reshape(-1, 4), scalar_first=True).as_matrix().reshape(*shape, 3, 3)


def _yaw_quats(heading: np.ndarray) -> np.ndarray:
    h = 0.5 * np.asarray(heading, np.float64)
    return np.stack([np.cos(h), np.zeros_like(h), np.zeros_like(h), np.sin(h)], axis=-1)


def _end_site(name: str, own_offset: np.ndarray) -> np.ndarray:
    """Offset of a leaf's End Site in BVH coordinates (the joint's rest frame)."""
    if name == "head":
        return MAP_TO_BVH @ np.array([0.0, 0.0, 0.2])
    if name.endswith("foot"):
        return MAP_TO_BVH @ np.array([0.15, 0.0, -0.05])  # toes: forward (+x) and down
    if np.linalg.norm(own_offset) > 1e-6:
        return 0.3 * own_offset  # continue the bone (hands)
    return MAP_TO_BVH @ np.array([0.0, 0.0, 0.75])  # a lone pelvis: up to the head


def bvh_text(names, parents, body_pos: np.ndarray, body_rot: np.ndarray, frame_time: float) -> str:
    """BVH (metres, Y up) of a body tree: positions (T, J, 3) and world quaternions (T, J, 4 wxyz), map frame."""
    names, parents = tuple(names), tuple(parents)
    T, J = body_pos.shape[:2]
    if T == 0:
        raise ChatDynError("cannot write a BVH with no frames")
    if frame_time <= 0:
        raise ChatDynError(f"BVH frame time must be positive, got {frame_time}")
    C = MAP_TO_BVH
    P = body_pos @ C.T  # (T, J, 3) in BVH coordinates
    R = C @ _quat_wxyz_to_matrix(body_rot) @ C.T  # world rotations in BVH coordinates
    offsets = np.zeros((J, 3))
    local = np.empty_like(R)
    local[:, 0] = R[:, 0]
    for j in range(1, J):
        p = parents[j]
        rel = np.einsum("tji,tj->ti", R[:, p], P[:, j] - P[:, p])  # R_p^T (P_j - P_p)
        offsets[j] = np.median(rel, axis=0)  # constant for a rigid skeleton; median shrugs off noise
        local[:, j] = np.einsum("tji,tjk->tik", R[:, p], R[:, j])  # R_p^-1 R_j
    euler = Rotation.from_matrix(local.reshape(-1, 3, 3)).as_euler(BVH_EULER, degrees=True).reshape(T, J, 3)
    euler = np.unwrap(euler, period=360.0, axis=0)  # no 360-degree jumps between frames

    children = {j: [c for c in range(J) if parents[c] == j] for j in range(J)}
    lines = ["HIERARCHY"]
    rot_channels = " ".join(f"{a}rotation" for a in BVH_EULER)

    def emit(j: int, depth: int):
        pad = "  " * depth
        head = "ROOT" if parents[j] < 0 else "JOINT"
        lines.append(f"{pad}{head} {names[j]}")
        lines.append(f"{pad}{{")
        lines.append(f"{pad}  OFFSET {offsets[j][0]:.6f} {offsets[j][1]:.6f} {offsets[j][2]:.6f}")
        if parents[j] < 0:
            lines.append(f"{pad}  CHANNELS 6 Xposition Yposition Zposition {rot_channels}")
        else:
            lines.append(f"{pad}  CHANNELS 3 {rot_channels}")
        for c in children[j]:
            emit(c, depth + 1)
        if not children[j]:
            e = _end_site(names[j], offsets[j])
            lines.append(f"{pad}  End Site")
            lines.append(f"{pad}  {{")
            lines.append(f"{pad}    OFFSET {e[0]:.6f} {e[1]:.6f} {e[2]:.6f}")
            lines.append(f"{pad}  }}")
        lines.append(f"{pad}}}")

    order = []  # joints in the order the hierarchy lists them (depth first): motion columns follow it

    def walk(j: int):
        order.append(j)
        for c in children[j]:
            walk(c)

    emit(0, 0)
    walk(0)
    if len(order) != J:
        raise ChatDynError("BVH needs one tree rooted at body 0")
    lines += ["MOTION", f"Frames: {T}", f"Frame Time: {frame_time:.6f}"]
    cols = [P[:, 0]] + [euler[:, j] for j in order]
    motion = np.concatenate(cols, axis=1)
    row_fmt = " ".join(["%.5f"] * motion.shape[1])  # one %-format per row: ~5x faster than per value
    lines += [row_fmt % tuple(row) for row in motion.tolist()]
    return "\n".join(lines) + "\n"


def write_bvh(actor: ActorPlan, path: str | Path) -> Path:
    """One pedestrian as BVH: the full skeleton when it has body_pos + body_rot, else its pelvis track."""
    frames, _ = actor_frames(actor)
    t = frames["t"]
    rate = frame_rate(t)
    frame_time = 1.0 / rate if rate else 0.1
    bodies = actor_bodies(actor, len(t))
    if bodies is not None and bodies["body_rot"] is not None:
        text = bvh_text(bodies["bodies"], bodies["body_parents"], bodies["body_pos"], bodies["body_rot"], frame_time)
    else:
        pos = np.stack([frames["x"], frames["y"], np.full(len(t), PELVIS_HEIGHT)], axis=-1)[:, None]
        text = bvh_text(("pelvis",), (-1,), pos, _yaw_quats(frames["heading"])[:, None], frame_time)
    path = Path(path)
    path.write_text(text)
    return path


# ---------------------------------------------------------------------------------------------
# CSV, npz, everything
# ---------------------------------------------------------------------------------------------

def _first(frames: dict, keys) -> np.ndarray | None:
    for k in keys:
        if k in frames and frames[k].ndim == 1:
            return frames[k]
    return None


def vehicle_columns(actor: ActorPlan) -> dict[str, np.ndarray]:
    """t, x, y, heading, speed, steer, accel of a vehicle. steer/accel come from the executor when it
    recorded them; otherwise accel is the finite difference of speed and steer the kinematic-bicycle
    angle atan(wheelbase * yaw rate / speed) with wheelbase = 0.6 x length."""
    f, _ = actor_frames(actor)
    t = f["t"]
    steer, accel = _first(f, _STEER_KEYS), _first(f, _ACCEL_KEYS)
    if len(t) > 1:
        if accel is None:
            accel = np.gradient(f["speed"], t)
        if steer is None:
            yaw_rate = np.gradient(np.unwrap(f["heading"]), t)
            wheelbase = float(actor.extra.get("wheelbase", WHEELBASE_FRACTION * actor.length))
            steer = np.arctan(wheelbase * yaw_rate / np.maximum(f["speed"], 0.5))
    zeros = np.zeros(len(t))
    return {"t": t, "x": f["x"], "y": f["y"], "heading": f["heading"], "speed": f["speed"],
            "steer": zeros if steer is None else steer, "accel": zeros if accel is None else accel}


def write_vehicles_csv(scene: ScenePlan, path: str | Path) -> Path:
    path = Path(path)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        cols = ("t", "x", "y", "heading", "speed", "steer", "accel")
        w.writerow(("actor_id",) + cols)
        for a in scene.actors:
            if a.kind != "vehicle":
                continue
            c = vehicle_columns(a)
            for i in range(len(c["t"])):
                w.writerow([a.id] + [f"{c[k][i]:.4f}" for k in cols])
    return path


def write_npz(scene: ScenePlan, path: str | Path) -> Path:
    """Per-frame arrays under a{i}_{key} (actor order in actor_ids); np.load(..., allow_pickle=False) reads it."""
    arrays = {"actor_ids": np.array([a.id for a in scene.actors], dtype=np.str_),
              "actor_kinds": np.array([a.kind for a in scene.actors], dtype=np.str_),
              "fps": np.array(scene_fps(scene))}
    for i, a in enumerate(scene.actors):
        frames, _ = actor_frames(a)
        arrays[f"a{i}_fps"] = np.array(frame_rate(frames["t"]) or arrays["fps"])
        for k, v in frames.items():
            arrays[f"a{i}_{k}"] = v
        bodies = actor_bodies(a, len(frames["t"])) if "body_pos" in a.extra else None
        if bodies is not None:
            arrays[f"a{i}_body_pos"] = bodies["body_pos"].astype(np.float32)
            arrays[f"a{i}_body_parents"] = np.array(bodies["body_parents"], np.int32)
            if bodies["body_rot"] is not None:
                arrays[f"a{i}_body_rot"] = bodies["body_rot"].astype(np.float32)
    path = Path(path)
    with path.open("wb") as fh:
        np.savez_compressed(fh, **arrays)
    return path


def safe_name(actor_id: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", actor_id).strip(".") or "actor"


def write_scene(scene: ScenePlan, graph, out_dir: str | Path, *, video: bool = False, viewer: bool = False,
                video_fps: float = 10.0) -> dict:
    """Write scene.json, scene.npz, <pedestrian>.bvh, vehicles.csv and map.json (when graph is given)
    into out_dir; with video/viewer also scene.mp4 (or .gif) and index.html. Returns their paths:
    {"scene", "npz", "vehicles_csv", "bvh": {actor id: path}, "map", "video", "viewer"}."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: dict = {"scene": save_json(scene_dict(scene), out / "scene.json"), "npz": write_npz(scene, out / "scene.npz"),
                   "vehicles_csv": write_vehicles_csv(scene, out / "vehicles.csv"), "bvh": {}}
    used = set()
    for a in scene.actors:
        if a.kind != "pedestrian":
            continue
        name = safe_name(a.id)
        while name in used:
            name += "_"
        used.add(name)
        paths["bvh"][a.id] = write_bvh(a, out / f"{name}.bvh")
    if graph is not None:
        paths["map"] = save_json(graph.to_dict(), out / "map.json")
    if video:
        from .video import render_video

        paths["video"] = render_video(scene, graph, out / "scene.mp4", fps=video_fps)
    if viewer:
        from .viewer import write_viewer

        paths["viewer"] = write_viewer(out)
    return paths


def trajectory_of(actor: ActorPlan) -> Trajectory:
    """The actor's executed frames as a Trajectory (its plan when it was not executed)."""
    f, _ = actor_frames(actor)
    return Trajectory(**{k: f[k] for k in TRAJ_KEYS})

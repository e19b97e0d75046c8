"""The contract between layers: plan JSON and scene JSON (metres, seconds, radians, map frame).

One schema for the planner's output (`ScenePlan`), the executors' input, and the scene files:
an executed actor is the same `ActorPlan` with `frames` filled in.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import orjson

from .errors import ChatDynError

SCHEMA_VERSION = 1
ACTOR_KINDS = ("vehicle", "pedestrian")
INTERACTION_TYPES = ("push", "pat", "arm_around_shoulder")
TRAJ_KEYS = ("t", "x", "y", "heading", "speed")

# Default footprints (length, width, height in metres).
VEHICLE_SIZE = {"car": (4.5, 1.8, 1.5), "taxi": (4.6, 1.8, 1.5), "truck": (8.0, 2.5, 3.2), "bus": (12.0, 2.55, 3.2),
                "van": (5.2, 2.0, 2.1), "motorcycle": (2.1, 0.8, 1.3), "bicycle": (1.8, 0.6, 1.6)}
PEDESTRIAN_SIZE = (0.5, 0.5, 1.7)


@dataclass
class Trajectory:
    """A timed path sampled at a fixed dt."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray

    def __post_init__(self):
        for k in TRAJ_KEYS:
            setattr(self, k, np.asarray(getattr(self, k), dtype=np.float64).reshape(-1))
        n = len(self.t)
        if any(len(getattr(self, k)) != n for k in TRAJ_KEYS):
            raise ChatDynError("trajectory arrays differ in length: " + ", ".join(f"{k}={len(getattr(self, k))}" for k in TRAJ_KEYS))
        if not all(np.all(np.isfinite(getattr(self, k))) for k in TRAJ_KEYS):
            raise ChatDynError("trajectory contains NaN or infinite values")

    def __len__(self):
        return len(self.t)

    @property
    def xy(self) -> np.ndarray:
        return np.stack([self.x, self.y], axis=1)

    @property
    def dt(self) -> float:
        return float(self.t[1] - self.t[0]) if len(self.t) > 1 else 0.1

    def to_dict(self) -> dict:
        return {k: np.round(getattr(self, k), 4).tolist() for k in TRAJ_KEYS}

    @classmethod
    def from_dict(cls, d: dict, where: str = "trajectory") -> "Trajectory":
        if not isinstance(d, dict):
            raise ChatDynError(f"{where}: expected an object with keys {TRAJ_KEYS}")
        missing = [k for k in TRAJ_KEYS if k not in d]
        if missing:
            raise ChatDynError(f"{where}: missing {', '.join(missing)}")
        try:
            return cls(**{k: d[k] for k in TRAJ_KEYS})
        except (TypeError, ValueError) as e:
            raise ChatDynError(f"{where}: {e}") from e


@dataclass
class ActorPlan:
    id: str
    name: str
    kind: str  # vehicle | pedestrian
    movement: str  # vocabulary word, e.g. "turn_left", "cross_road"
    trajectory: Trajectory
    behavior: str = ""  # free text for pedestrians ("waving"), "" when none
    length: float = 4.5
    width: float = 1.8
    height: float = 1.5
    depend: list = field(default_factory=lambda: [None, "none"])  # [agent id, start|end|trajectory|none]
    speed_change: int = 0
    guide: str = ""
    keypoints: list = field(default_factory=list)  # resolved keypoints [{"type", "x", "y", ...}]
    frames: dict | None = None  # executed states, filled by the executors
    extra: dict = field(default_factory=dict)  # executor outputs beyond frames (body_pos, ...)

    def to_dict(self) -> dict:
        d = {
            "id": self.id, "name": self.name, "kind": self.kind, "movement": self.movement,
            "behavior": self.behavior, "length": self.length, "width": self.width, "height": self.height,
            "depend": self.depend, "speed_change": self.speed_change, "guide": self.guide,
            "keypoints": self.keypoints, "trajectory": self.trajectory.to_dict(),
        }
        if self.frames is not None:
            d["frames"] = self.frames
        d.update(self.extra)
        return d

    @classmethod
    def from_dict(cls, d: dict, i: int = 0) -> "ActorPlan":
        where = f"actor {d.get('id', i) if isinstance(d, dict) else i}"
        if not isinstance(d, dict):
            raise ChatDynError(f"{where}: expected an object")
        for k in ("id", "kind", "trajectory"):
            if k not in d:
                raise ChatDynError(f"{where}: missing '{k}'")
        if d["kind"] not in ACTOR_KINDS:
            raise ChatDynError(f"{where}: kind must be one of {ACTOR_KINDS}, not {d['kind']!r}")
        known = {"id", "name", "kind", "movement", "behavior", "length", "width", "height", "depend",
                 "speed_change", "guide", "keypoints", "trajectory", "frames"}
        return cls(
            id=str(d["id"]), name=str(d.get("name", d["id"])), kind=d["kind"], movement=str(d.get("movement", "")),
            trajectory=Trajectory.from_dict(d["trajectory"], f"{where} trajectory"),
            behavior=str(d.get("behavior") or ""), length=float(d.get("length", 4.5)),
            width=float(d.get("width", 1.8)), height=float(d.get("height", 1.5)),
            depend=list(d.get("depend") or [None, "none"]), speed_change=int(d.get("speed_change", 0)),
            guide=str(d.get("guide", "")), keypoints=list(d.get("keypoints") or []), frames=d.get("frames"),
            extra={k: v for k, v in d.items() if k not in known},
        )


@dataclass
class ScenePlan:
    instruction: str
    map: str
    dt: float
    actors: list[ActorPlan]
    interactions: list[dict] = field(default_factory=list)  # [{"type": "push", "actors": [a, b]}]
    schedule: list = field(default_factory=list)  # planning order, e.g. [["car_0"], ["ped_0", "ped_1"]]
    notes: list[str] = field(default_factory=list)  # what the planner could not do (unresolved collisions, ...)
    seed: int = 0
    extra: dict = field(default_factory=dict)

    @property
    def duration(self) -> float:
        return max((float(a.trajectory.t[-1]) for a in self.actors if len(a.trajectory)), default=0.0)

    def actor(self, actor_id: str) -> ActorPlan:
        for a in self.actors:
            if a.id == actor_id:
                return a
        raise KeyError(actor_id)

    def to_dict(self) -> dict:
        d = {
            "schema": SCHEMA_VERSION, "instruction": self.instruction, "map": self.map, "dt": self.dt,
            "seed": self.seed, "actors": [a.to_dict() for a in self.actors], "interactions": self.interactions,
            "schedule": self.schedule, "notes": self.notes,
        }
        d.update(self.extra)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ScenePlan":
        if not isinstance(d, dict):
            raise ChatDynError("plan: expected a JSON object")
        for k in ("instruction", "map", "actors"):
            if k not in d:
                raise ChatDynError(f"plan: missing '{k}'")
        if not isinstance(d["actors"], list):
            raise ChatDynError("plan: 'actors' must be a list")
        actors = [ActorPlan.from_dict(a, i) for i, a in enumerate(d["actors"])]
        ids = [a.id for a in actors]
        if len(set(ids)) != len(ids):
            raise ChatDynError(f"plan: duplicate actor ids {sorted({i for i in ids if ids.count(i) > 1})}")
        known = {"schema", "instruction", "map", "dt", "seed", "actors", "interactions", "schedule", "notes"}
        return cls(
            instruction=str(d["instruction"]), map=str(d["map"]), dt=float(d.get("dt", 0.1)), actors=actors,
            interactions=list(d.get("interactions") or []), schedule=list(d.get("schedule") or []),
            notes=list(d.get("notes") or []), seed=int(d.get("seed", 0)),
            extra={k: v for k, v in d.items() if k not in known},
        )


def dumps(obj: Any) -> bytes:
    if hasattr(obj, "to_dict"):
        obj = obj.to_dict()
    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_INDENT_2)


def save_json(obj: Any, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(dumps(obj))
    return path


def load_plan(path: str | Path) -> ScenePlan:
    path = Path(path)
    try:
        data = orjson.loads(path.read_bytes())
    except orjson.JSONDecodeError as e:
        raise ChatDynError(f"{path}: not valid JSON ({e})") from e
    try:
        return ScenePlan.from_dict(data)
    except ChatDynError as e:
        raise ChatDynError(f"{path}: {e}") from e

"""Public API of the high-level planner: instructions in, timed trajectories for every actor out.

    >>> from chatdyn.plan.planner import plan_scenes
    >>> plans = plan_scenes(["a car turns left", "a taxi overtakes a slow truck"], "procedural:intersection")

All scenes of a batch, and the independent actors of each scene, are asked concurrently (the LLM
client bounds requests in flight). Without a configured server the offline planner answers.
A scene that cannot be planned comes back as a `PlanFailure` in its place, with the reason.
"""

from __future__ import annotations

import asyncio
import math
import re
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from .. import geometry as geo
from ..errors import ChatDynError, LLMError, PlanError
from ..map import LaneGraph, load_map
from ..map.graph import DRIVABLE, DRIVING
from ..schema import PEDESTRIAN_SIZE, VEHICLE_SIZE, ActorPlan, ScenePlan, Trajectory
from . import agents, collisions, curves
from . import keypoints as kp
from .offline import OfflineLLM

DEFAULT_DURATION = 12.0
DT = 0.1
SPEED_FACTOR = {-1: 0.5, 0: 1.0, 1: 1.5}


@dataclass(frozen=True)
class PlanConfig:
    duration: float = DEFAULT_DURATION
    dt: float = DT
    lateral_accel: float = curves.VEHICLE_LATERAL_ACCEL  # vehicles slow for curves
    candidates: int = 14  # start poses resolved per actor
    resolve_collisions: bool = True
    placement_retries: int = 3  # re-draw the start poses of the whole scene when an actor finds no free start


class PlacementError(PlanError):
    """Every start an actor could take overlaps an actor placed before it: another draw may succeed."""


@dataclass
class PlanFailure:
    instruction: str
    error: str
    kind: str = "PlanError"
    seconds: float = 0.0

    def to_dict(self) -> dict:
        return {"instruction": self.instruction, "error": self.error, "kind": self.kind}


# ----------------------------------------------------------------------------------- map summary

def map_summary(graph: LaneGraph) -> str:
    s = graph.summary()
    kinds = ", ".join(f"{v} {k}" for k, v in sorted(s["kinds"].items()))
    turns = ", ".join(f"{v} {k}-turn" for k, v in sorted(s["turning_lanes"].items())) or "no turning lanes"
    multi = any(l.left_neighbor or l.right_neighbor for l in graph.lanes.values() if l.kind in DRIVING)
    return (f"{graph.source}: {kinds} lanes; {turns} connectors; "
            f"{'several' if multi else 'one'} lane(s) per direction; {graph.traffic}-hand traffic")


# ------------------------------------------------------------------------------------- realising

@dataclass
class Scene:
    """Geometry state of one scene while its actors are realised."""

    graph: LaneGraph
    cfg: PlanConfig
    rng: np.random.Generator
    oracle: dict
    plans: dict[str, ActorPlan] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    exempt: set = field(default_factory=set)
    focus: np.ndarray = field(default_factory=lambda: np.zeros(2))
    lane_cache: dict = field(default_factory=dict)


def footprint(agent: dict) -> kp.Footprint:
    if agent["type"] == "pedestrian":
        return kp.Footprint("pedestrian", PEDESTRIAN_SIZE[0], PEDESTRIAN_SIZE[1])
    length, width, _ = VEHICLE_SIZE.get(agent["category"], VEHICLE_SIZE["car"])
    return kp.Footprint("vehicle", length, width)


def _dependency(plan: ActorPlan) -> kp.Dependency:
    tr = plan.trajectory
    return kp.Dependency(plan.id, plan.kind, np.array([tr.x[0], tr.y[0]]), float(tr.heading[0]),
                         np.array([tr.x[-1], tr.y[-1]]), float(tr.heading[-1]), plan.length, plan.width)


def _what(agent: dict) -> str:
    return agent["movement"].replace("_", " ")


def realise(scene: Scene, agent: dict, answer: dict) -> ActorPlan:
    """Place the actor, resolve its keypoints and time its path (collisions come later)."""
    aid, kind = agent["id"], agent["type"]
    fp = footprint(agent)
    dep_id, dep_kind = answer["depend"]
    dep_plan = scene.plans.get(dep_id) if dep_id else None
    if dep_id and dep_plan is None:
        raise PlanError(f"actor {aid} ({_what(agent)}): depends on {dep_id}, which has no plan yet")
    dep = _dependency(dep_plan) if dep_plan is not None else None
    kps = answer["keypoints"]
    v0 = float(agent["speed"])
    v_target = v0 * SPEED_FACTOR.get(int(answer["speed_change"]), 1.0)
    static = agent["movement"] == "static" or not kps or (v0 <= 0 and v_target <= 0)
    if not static and _rel(agent)[0] in agents.PLACE_RELATIONS:
        v0 = 0.0  # it waits at the place first: from rest there, up to its speed
    yielding = agent["movement"] == "yield" and dep_plan is not None and dep_kind == "trajectory"
    if yielding:
        # Approach at the planned speed and let the yield re-timing slow it where the other one is;
        # only when they never meet does the speed change alone express the yield.
        v_target = max(v_target, v0)
    if kps and kps[0].get("type") == 2 and kps[0].get("point") == "trajectory":
        traj, records = _shadow(scene, agent, answer, fp, dep_plan, kps[0])
    elif static:
        traj, records = _place_static(scene, agent, fp, dep_plan)
    else:
        traj, records = _place_moving(scene, agent, answer, fp, dep, dep_plan, v0, v_target)
    plan = ActorPlan(
        id=aid, name=agent["name"], kind=kind, movement=agent["movement"], trajectory=traj,
        behavior=answer.get("behavior", "") if kind == "pedestrian" else "", length=fp.length, width=fp.width,
        height=(PEDESTRIAN_SIZE[2] if kind == "pedestrian" else VEHICLE_SIZE.get(agent["category"], VEHICLE_SIZE["car"])[2]),
        depend=list(answer["depend"]), speed_change=int(answer["speed_change"]), guide=agent["guide"],
        keypoints=records, extra={"category": agent["category"], "start": agent["start"]},
    )
    if yielding:
        before = plan.trajectory
        plan.trajectory = _keep_clear(scene, plan, dep_plan)
        if plan.trajectory is before and int(answer["speed_change"]) < 0:
            slowed = float(v0 * SPEED_FACTOR[-1])
            plan.trajectory, plan.keypoints = _place_moving(scene, agent, answer, fp, dep, dep_plan, v0, slowed)
    scene.plans[aid] = plan
    return plan


def summarise(agent: dict, plan: ActorPlan) -> dict:
    tr = plan.trajectory
    return {"type": plan.kind, "movement": plan.movement,
            "start": [round(float(tr.x[0]), 2), round(float(tr.y[0]), 2), round(float(tr.heading[0]), 3)],
            "end": [round(float(tr.x[-1]), 2), round(float(tr.y[-1]), 2), round(float(tr.heading[-1]), 3)]}


def _body(plan: ActorPlan) -> collisions.Body:
    moving = float(np.max(plan.trajectory.speed)) > 1e-6 if len(plan.trajectory) else False
    return collisions.Body(plan.id, plan.kind, plan.length, plan.width, plan.trajectory, movable=moving)


def _keep_clear(scene: Scene, plan: ActorPlan, other: ActorPlan) -> Trajectory:
    """Yield: re-time so the actor stays clear of the other one (a wider margin than contact)."""
    me, them = _body(plan), _body(other)
    clear = 1.5 if other.kind == "pedestrian" else 1.0
    others = [_body(p) for p in scene.plans.values() if p.id != plan.id]
    new = collisions.retime_clear(me, them, others, scene.exempt, clear_margin=clear)
    if new is None:
        scene.notes.append(f"{plan.id}: could not time the yield to {other.id} without meeting it")
        return plan.trajectory
    return new


# --------------------------------------------------------------------------------- trajectories

def _dedupe(points: list, min_gap: float = 0.4) -> tuple[np.ndarray, np.ndarray]:
    xy, hs = [], []
    for p, h in points:
        p = np.asarray(p, float)
        if xy and np.linalg.norm(p - xy[-1]) < min_gap:
            continue
        xy.append(p)
        hs.append(float(h) if h is not None and np.isfinite(h) else np.nan)
    return np.array(xy), np.array(hs)


def _time_path(scene: Scene, kind: str, points: list, v0: float, v_target: float, stop: bool) -> Trajectory:
    cfg = scene.cfg
    xy, hs = _dedupe(points)
    if len(xy) < 2:
        h = hs[0] if len(hs) and np.isfinite(hs[0]) else 0.0
        return curves.static_trajectory(np.array([xy[0], xy[0] + [math.cos(h), math.sin(h)]]), cfg.duration, cfg.dt)
    if kind == "pedestrian":
        return curves.keypoints_to_trajectory(xy, max(v0, 0.3), max(v_target, 0.3), cfg.duration, cfg.dt, headings=hs,
                                              stop_at_end=True, accel=1.0, decel=1.5)
    return curves.keypoints_to_trajectory(xy, v0, v_target, cfg.duration, cfg.dt, headings=hs, stop_at_end=stop,
                                          lateral_accel=cfg.lateral_accel)


def _extend(scene: Scene, res: kp.Resolved, kind: str, v_target: float, start_xy) -> kp.Resolved:
    """Keep non-stopping actors moving: lengthen the path along the lanes to what the duration needs."""
    if res.stop:
        return res
    pts = [np.asarray(start_xy)] + [p for p, _ in res.points]
    have = geo.length(geo.as_polyline(np.array(pts))) if len(pts) > 1 else 0.0
    need = v_target * scene.cfg.duration * 1.1 + 5.0
    if kind == "pedestrian" or have >= need or res.cursor.lane is None:
        return res
    more, cur, walked = kp.walk(scene.graph, res.cursor, need - have, kind)
    stop = walked < need - have - 1.0  # the map ends: come to a halt before its edge
    return replace(res, points=res.points + more, cursor=cur, stop=stop or res.stop)


def _place_moving(scene: Scene, agent: dict, answer: dict, fp, dep, dep_plan, v0, v_target):
    g = scene.graph
    kind = agent["type"]
    aid = agent["id"]
    what = _what(agent)
    kps = answer["keypoints"]
    cands = _candidates(scene, agent, answer, fp, dep_plan)
    if not cands:
        raise PlanError(f"actor {aid} ({what}): no start on {g.source} fits: {_missing_feature(scene, agent, kps)}")
    best = None
    errors = []
    for score0, cur in cands[: scene.cfg.candidates]:
        try:
            res = kp.resolve(g, cur, kps, kind, fp, dep, aid, what)
        except PlanError as e:
            errors.append(str(e))
            continue
        except ChatDynError as e:
            errors.append(f"actor {aid} ({what}): {e}")
            continue
        res = _extend(scene, res, kind, v_target, cur.xy)
        if kind == "pedestrian":
            cur = kp.face_first_waypoint(cur, res.points)
        traj = _time_path(scene, kind, [(cur.xy, cur.heading)] + res.points, v0, v_target, res.stop)
        score = score0 + _full_score(scene, agent, answer, fp, traj, res, dep_plan, v_target)
        if score is None or not np.isfinite(score):
            continue
        if best is None or score < best[0]:
            best = (score, traj, res, cur)
    if best is None:
        if errors:
            raise PlanError(errors[0])
        raise PlacementError(f"actor {aid} ({what}): every start on {g.source} overlaps another actor")
    _, traj, res, cur = best
    records = [{"type": "start", "x": round(float(cur.xy[0]), 3), "y": round(float(cur.xy[1]), 3),
                "heading": round(float(cur.heading), 4), "lane": cur.lane}] + res.records
    return traj, records


def _missing_feature(scene: Scene, agent: dict, kps: list) -> str:
    for k in kps:
        if k.get("type") == 0 and k.get("direction") in ("left", "right"):
            return f"no lane on {scene.graph.source} has a {k['direction']}-turn successor ahead"
        if k.get("type") == 0 and k.get("position") in ("left", "right"):
            return f"no lane on {scene.graph.source} has a lane to its {k['position']}"
        if k.get("type") == 1 and k.get("relation") == "same_direction_adjacent":
            side = k.get("side", "left")
            return f"no lane on {scene.graph.source} has a same-direction lane " + \
                ("beside it" if side == "either" else f"to its {side}")
        if k.get("type") == 1 and k.get("relation") == "opposite_direction_adjacent":
            return f"no lane on {scene.graph.source} has an opposite-direction lane beside it"
    kinds = "sidewalks or crosswalks" if agent["type"] == "pedestrian" else "driving lanes"
    return f"the map has no {kinds} for it"


def _rel(agent: dict) -> tuple[str, str | None]:
    st = agent.get("start") or {}
    return st.get("relation", "none"), st.get("of")


def _candidates(scene: Scene, agent: dict, answer: dict, fp, dep_plan) -> list[tuple[float, kp.Cursor]]:
    """Start cursors that fit the movement, cheapest pre-score first."""
    g = scene.graph
    kind = agent["type"]
    kps = answer["keypoints"]
    rel, of = _rel(agent)
    ref = scene.plans.get(of) if of else None
    if ref is None and dep_plan is not None and answer["depend"][1] in ("start", "trajectory"):
        ref = dep_plan
    v0 = float(agent["speed"])
    duration = scene.cfg.duration
    direct = [c for c in _relative_starts(scene, agent, fp, rel, ref)
              if kp.lane_supports(g, c, kps, kind, scene.lane_cache)]
    if direct:
        return [(0.0 + 0.5 * i, c) for i, c in enumerate(direct)]
    if rel in agents.PLACE_RELATIONS:  # waits at the junction / crosswalk, then moves
        there = [(s0, c) for s0, c in _place_starts(scene, kind, fp, rel) if kp.lane_supports(g, c, kps, kind,
                                                                                                  scene.lane_cache)]
        if there:
            return sorted(there, key=lambda r: r[0])
    _note_relation_fallback(scene, agent, rel, ref)
    pool = kp.vehicle_candidates(g) if kind == "vehicle" else kp.pedestrian_candidates(g)
    out = []
    mv = agent["movement"]
    need_back, need_ahead = _room_needed(scene, agent, fp)
    followers_turn = _turning_followers(scene, agent, fp)
    # Others meet this agent at a junction (oncoming, crossing): it should be approaching one.
    approach = any((o.get("start") or {}).get("of") == agent["id"] and o["start"]["relation"] in ("oncoming", "crossing")
                   for o in scene.oracle["agents"])
    for c in pool:
        if not kp.lane_supports(g, c, kps, kind, scene.lane_cache):
            continue
        if agent["start"].get("lane", "any") in ("left", "right") and kind == "vehicle":
            lane_side = agent["start"]["lane"]
            has = kp.side_lane(g, c.lane, 1, lane_side, same_only=True) is not None
            multi = kp.side_lane(g, c.lane, 1, "left", same_only=True) or kp.side_lane(g, c.lane, 1, "right", same_only=True)
            if multi and has:
                continue  # not the outermost lane on that side
        s = 0.02 * float(np.linalg.norm(c.xy - scene.focus))
        if kind == "vehicle":
            dj = kp.junction_distance(g, c.lane, c.s)
            if mv in ("turn_left", "turn_right", "yield", "stop") or any(k.get("direction") in ("left", "right")
                                                                       for k in kps if k.get("type") == 0):
                pref = float(np.clip(v0 * duration * 0.3, 10.0, 40.0))
                s += 0.3 * abs((dj if np.isfinite(dj) else 80.0) - pref)
            elif mv == "straight":
                s += 0.1 * abs((dj if np.isfinite(dj) else 80.0) - 30.0)  # through a junction, not away from it
            elif mv in ("lane_change_left", "lane_change_right", "lane_change", "overtake", "pull_over", "u_turn"):
                room = g.lanes[c.lane].length - c.s
                s += 0.15 * max(0.0, 40.0 - room)
                if mv == "u_turn":
                    s += 0.1 * abs((dj if np.isfinite(dj) else 30.0) - 25.0)
            if dep_plan is not None and dep_plan.kind == "pedestrian":
                # Pick-ups and yields: start some way before the pedestrian, heading toward them,
                # a pick-up with the pedestrian on the kerb side.
                p = np.array([dep_plan.trajectory.x[0], dep_plan.trajectory.y[0]])
                to = p - c.xy
                dist = float(np.linalg.norm(to))
                fwd = np.array([math.cos(c.heading), math.sin(c.heading)])
                cosang = float(np.dot(to, fwd)) / max(dist, 1e-6)
                want = float(np.clip(v0 * duration * 0.4, 20.0, 45.0))
                s += 0.3 * abs(dist - want) + 10.0 * (1.0 - cosang)
                if mv == "pull_over":
                    left_of = float(fwd[0] * to[1] - fwd[1] * to[0]) > 0
                    s += 15.0 if left_of == (g.traffic == "right") else 0.0
        else:
            if mv == "cross_road":
                s += 0.0 if c.at_crosswalk else (4.0 if g.kind_ids("crosswalk") else 0.0)
            elif c.at_crosswalk:
                s += 20.0
            elif mv == "walk_sidewalk":
                room = (g.lanes[c.lane].length - c.s) if c.sign > 0 else c.s
                s += 0.5 * max(0.0, v0 * duration - room)
            if mv == "static" or (g.lanes[c.lane].length < 10.0 and not c.at_crosswalk):
                s += 1.0 if g.lanes[c.lane].length < 10.0 else 0.0
        if kind == "vehicle" and need_back > 0 and kp.shift_along(g, c, -need_back, kind) is None:
            s += 25.0
        if kind == "vehicle" and followers_turn:
            dj = kp.junction_distance(g, c.lane, c.s)
            s += 0.3 * abs((dj if np.isfinite(dj) else 80.0) - followers_turn)
        if kind == "vehicle" and need_ahead > 0:
            _, _, walked = kp.walk(g, c, need_ahead, kind)
            s += 0.3 * max(0.0, need_ahead - walked)
        elif kind == "vehicle" and need_ahead < 0:
            dj = kp.junction_distance(g, c.lane, c.s)
            s += 0.5 * max(0.0, -need_ahead - dj) if np.isfinite(dj) else 40.0
        if not (kind == "vehicle" and rel == "near" and dep_plan is not None and ref is dep_plan):
            s += _relation_prescore(scene, c, kind, rel, ref)
        if approach and kind == "vehicle":
            dj = kp.junction_distance(g, c.lane, c.s)
            s += 0.3 * abs(dj - 25.0) if np.isfinite(dj) else 30.0
        s += float(scene.rng.uniform(0.0, 1.5))
        out.append((s, c))
    out.sort(key=lambda r: r[0])
    return out


def _room_needed(scene: Scene, agent: dict, fp) -> tuple[float, float]:
    """Room behind / ahead this agent needs because others start behind it or overtake it."""
    back = ahead = 0.0
    for other in scene.oracle["agents"]:
        st = other.get("start") or {}
        if st.get("of") != agent["id"] or other["id"] == agent["id"]:
            continue
        ofp = footprint(other)
        if st.get("relation") == "behind":
            back = max(back, (fp.length + ofp.length) / 2 + 11.0)
        if other["movement"] == "overtake":
            ahead = max(ahead, float(agent["speed"]) * scene.cfg.duration + 25.0)
            if re.search(r"overtake.*\bthen (turn|make a u)", other.get("guide", ""), re.IGNORECASE):
                ahead = -(float(agent["speed"]) * scene.cfg.duration + 25.0)  # a junction must follow the pass
    return back, ahead


def _turning_followers(scene: Scene, agent: dict, fp) -> float:
    """Junction distance this agent should start at so that someone starting behind it can still
    make its turn within the scene (0 when nobody behind it turns)."""
    want = 0.0
    for other in scene.oracle["agents"]:
        st = other.get("start") or {}
        if st.get("of") != agent["id"] or st.get("relation") != "behind":
            continue
        if other["movement"] in ("turn_left", "turn_right", "u_turn") or re.search(r"\bturn (left|right)\b",
                                                                                other.get("guide", ""), re.IGNORECASE):
            gap = (fp.length + footprint(other).length) / 2 + 6.0
            pref = float(np.clip(float(other["speed"]) * scene.cfg.duration * 0.3, 10.0, 40.0))
            want = max(want, max(pref - gap, 5.0))
    return want


def _junction_gap(g, c: kp.Cursor, kind: str, ref: ActorPlan, rx: float, ry: float) -> float | None:
    """|difference| of the two vehicles' distances to their next junction (they meet there when the
    gap is small), or None when it does not apply (not two vehicles on lanes, no junction ahead)."""
    if not (kind == "vehicle" and ref.kind == "vehicle" and c.lane and ref.keypoints):
        return None
    lane_ref = ref.keypoints[0].get("lane")
    if lane_ref not in g.lanes:
        return None
    d1 = kp.junction_distance(g, c.lane, c.s)
    d2 = kp.junction_distance(g, lane_ref, g.frenet(lane_ref, [rx, ry])[0])
    return abs(d1 - d2) if np.isfinite(d1) and np.isfinite(d2) else None


def _relation_prescore(scene: Scene, c: kp.Cursor, kind: str, rel: str, ref: ActorPlan | None) -> float:
    if ref is None or rel == "none":
        return 0.0
    g = scene.graph
    rx, ry, rh = float(ref.trajectory.x[0]), float(ref.trajectory.y[0]), float(ref.trajectory.heading[0])
    dist = float(np.hypot(c.xy[0] - rx, c.xy[1] - ry))
    dh = c.heading - rh
    if rel in ("behind", "ahead", "beside"):
        # Only reached when the exact start does not suit the movement: the nearest thing to it.
        along = (c.xy[0] - rx) * math.cos(rh) + (c.xy[1] - ry) * math.sin(rh)
        across = -(c.xy[0] - rx) * math.sin(rh) + (c.xy[1] - ry) * math.cos(rh)
        want = {"behind": -15.0, "ahead": 15.0, "beside": 0.0}[rel]
        return 0.5 * abs(along - want) + (0.0 if rel == "beside" else 1.0) * abs(across) + 10.0 * (1 - math.cos(dh))
    if rel == "oncoming":
        s = 10.0 * (1.0 + math.cos(dh))
        gap = _junction_gap(g, c, kind, ref, rx, ry)
        return s + (0.2 * abs(dist - 35.0) if gap is None else 0.3 * gap)
    if rel == "crossing":
        s = 10.0 * abs(math.cos(dh))
        gap = _junction_gap(g, c, kind, ref, rx, ry)
        return s if gap is None else s + 0.3 * gap
    if rel == "near":
        s = 0.6 * abs(dist - (5.0 if kind == "pedestrian" else 12.0))
        if kind == "pedestrian":
            # Approach from behind the other (pushes and pats land on the back).
            behind = (c.xy[0] - rx) * math.cos(rh) + (c.xy[1] - ry) * math.sin(rh) < 0
            s += 0.0 if behind else 6.0
        return s
    if rel == "opposite_side":
        seg = np.linspace([rx, ry], c.xy, 12)
        crosses = bool(np.any(g.on_drivable(seg)))
        return (0.0 if crosses else 30.0) + 0.5 * abs(dist - 12.0)
    return 0.0


def _note_relation_fallback(scene: Scene, agent: dict, rel: str, ref: ActorPlan | None) -> None:
    """No exact start behind / ahead of / beside `ref` (no room on its lane, or none that suits the
    movement), or at the junction / crosswalk it was to wait at: the nearest start that suits the
    movement is used, and the plan's notes say so."""
    if rel in agents.PLACE_RELATIONS:
        note = f"{agent['id']}: no start {rel.replace('_', ' ')} suits its movement; it starts where the movement can"
    elif ref is not None and rel in ("behind", "ahead", "beside"):
        note = (f"{agent['id']}: no start {rel} {ref.id} suits its movement on this map (no room on that lane, "
                f"or the lane does not lead there); it starts at the nearest start that does")
    else:
        return
    if note not in scene.notes:
        scene.notes.append(note)


def _relative_starts(scene: Scene, agent: dict, fp, rel: str, ref: ActorPlan | None) -> list[kp.Cursor]:
    """Exact starts for 'behind', 'ahead' and 'beside' another agent."""
    if ref is None or rel not in ("behind", "ahead", "beside"):
        return []
    g = scene.graph
    kind = agent["type"]
    st = ref.keypoints[0] if ref.keypoints and ref.keypoints[0].get("type") == "start" else None
    rx, ry, rh = float(ref.trajectory.x[0]), float(ref.trajectory.y[0]), float(ref.trajectory.heading[0])
    if kind == "pedestrian":
        fwd = np.array([math.cos(rh), math.sin(rh)])
        left = np.array([-fwd[1], fwd[0]])
        base = np.array([rx, ry])
        if rel == "ahead" and ref.kind == "vehicle" and agent["movement"] == "cross_road" and g.kind_ids("sidewalk"):
            # "a child runs across the road in front of a car": from the kerb some way ahead of it
            out = []
            for ahead in (18.0, 24.0, 12.0, 30.0):
                m = g.nearest_lane(base + fwd * ((ref.length + fp.length) / 2 + ahead), None, kinds=("sidewalk",))
                s_ = min(max(float(m.s), 0.0), float(g.lanes[m.lane].length))
                xy, h = g.to_xy(m.lane, s_, 0.0)
                out.append(kp.Cursor(m.lane, s_, 1, np.asarray(xy, float), float(h)))
            return out
        # clear of the other's footprint (a car's side, not its centre line); gaps that pass the
        # spawn checks of standing (0.3 m) and moving (0.8 m) actors
        side = (ref.width + fp.width) / 2
        along = (ref.length + fp.length) / 2
        if rel == "beside":
            # next to a vehicle: its kerb side first (where a pedestrian waits by a car)
            first = -left if ref.kind == "vehicle" and g.traffic == "right" else left
            offs = [first * (side + 0.35), -first * (side + 0.35), first * (side + 0.9), -first * (side + 0.9)]
        elif rel == "behind":
            offs = [-fwd * (along + gap) for gap in (2.0, 3.5, 1.0)]
        else:
            offs = [fwd * (along + gap) for gap in (2.0, 3.5)]
        out = []
        for o in offs:
            p = base + o
            c = kp._off_lane_cursor(g, p, rh, "pedestrian")
            out.append(replace(c, xy=p, heading=rh))
        return out
    if st is None or st.get("lane") not in g.lanes or ref.kind != "vehicle":
        return []
    lane = st["lane"]
    s_ref = g.frenet(lane, [rx, ry])[0]
    cur = kp.cursor_at(g, lane, s_ref, 1, 0.0)
    gap0 = (ref.length + fp.length) / 2 + (8.0 if agent["movement"] in ("overtake", "follow") else 6.0)
    out = []
    if rel in ("behind", "ahead"):
        sign = -1.0 if rel == "behind" else 1.0
        for extra in (0.0, 3.0, 6.0, 10.0):
            c = kp.shift_along(g, cur, sign * (gap0 + extra), kind)
            if c is not None:
                out.append(c)
    else:
        for side in ("left", "right"):
            sl = kp.side_lane(g, lane, 1, side, same_only=True)
            if sl is not None:
                s_b = g.frenet(sl[0], [rx, ry])[0]
                out.append(kp.cursor_at(g, sl[0], s_b, 1, 0.0))
    return out


def _full_score(scene: Scene, agent: dict, answer: dict, fp, traj: Trajectory, res: kp.Resolved, dep_plan,
                v_target: float) -> float:
    """Quality of a resolved start: overlaps at spawn are excluded; conflicts with others, paths
    that end early, detours to agent points, and distance from the depended agent are penalised."""
    g = scene.graph
    me = collisions.Body(agent["id"], agent["type"], fp.length, fp.width, traj)
    rel, of = _rel(agent)
    related = {x for x in (of, answer["depend"][0]) if x}
    score = 0.0
    early = int(round(1.5 / scene.cfg.dt)) + 1
    for other in scene.plans.values():
        ob = _body(other)
        if frozenset((me.id, ob.id)) in scene.exempt:
            continue
        head = collisions.Body(me.id, me.kind, me.length, me.width, _head(traj, early))
        ohead = collisions.Body(ob.id, ob.kind, ob.length, ob.width, _head(other.trajectory, early))
        if collisions.pair_collision(head, ohead, margin=0.8) is not None:
            return math.inf
        c = collisions.pair_collision(me, ob)
        if c is not None and other.id not in related:
            score += 8.0 if ob.movable else 40.0
        elif c is not None and not ob.movable:
            score += 40.0
    if agent["type"] == "vehicle":
        on = g.on_drivable(traj.xy[:: 5])
        score += 30.0 * float(np.mean(~np.asarray(on)))
        if not res.stop:
            have = float(np.sum(np.hypot(np.diff(traj.x), np.diff(traj.y))))
            need = v_target * scene.cfg.duration * 0.85
            score += 0.3 * max(0.0, need - have)
    score += 2.0 * res.jumps
    if dep_plan is not None and dep_plan.kind == "pedestrian" and agent["movement"] == "pull_over":
        end = np.array([traj.x[-1], traj.y[-1]])
        ped = np.array([dep_plan.trajectory.x[0], dep_plan.trajectory.y[0]])
        score += 3.0 * max(0.0, float(np.linalg.norm(end - ped)) - 3.5)
    if dep_plan is not None and agent["movement"] in ("yield",) or rel in ("crossing", "oncoming") and of in scene.plans:
        other = dep_plan if agent["movement"] == "yield" and dep_plan is not None else scene.plans.get(of)
        if other is not None:
            d = np.hypot(traj.x - other.trajectory.x, traj.y - other.trajectory.y)
            score += 0.5 * float(np.min(d))  # they should actually meet
    return score


def _place_starts(scene: Scene, kind: str, fp, rel: str) -> list[tuple[float, kp.Cursor]]:
    """(pre-score, start) for an agent that waits at a place, and may move off from there: a vehicle
    at the stop line of a lane into a junction (a crosswalk: before a crosswalk across its lane),
    facing it, with starts a car length further back in case that spot is taken; a pedestrian on
    the kerb at a crosswalk's end facing the road (a corner: the same, on maps with crosswalks),
    else on the sidewalk nearest the junction."""
    g = scene.graph
    xwalks = [np.asarray(e[1]) for e in kp.crosswalk_ends(g)]
    junctions = [np.asarray(g.lanes[lid].centerline) for lid in g.lanes if g.lanes[lid].is_intersection]
    marks = np.array(xwalks) if xwalks else (np.concatenate(junctions) if junctions else np.zeros((0, 2)))
    tree = cKDTree(marks) if len(marks) else None

    def near(p) -> float:  # to the nearest crosswalk end, else junction centreline point
        return float(tree.query(p)[0]) if tree is not None else math.inf

    out = []
    if kind == "vehicle":
        for lid in g.kind_ids(DRIVING):
            lo = g.lanes[lid]
            if lo.is_intersection:
                continue
            for stop in _stop_lines(g, lid, rel):
                for k in range(3):  # the front 0.5 m before the line; then one and two car lengths back
                    st = stop - 0.5 - fp.length / 2 - k * (fp.length + 2.0)
                    if st < fp.length / 2:
                        break
                    c = kp.cursor_at(g, lid, float(st), 1, 0.0)
                    score = 0.02 * float(np.linalg.norm(c.xy - scene.focus)) + 2.0 * k
                    out.append((score + float(scene.rng.uniform(0, 1.5)), c))
    else:
        for c in kp.pedestrian_candidates(g):
            if c.at_crosswalk:
                score = 0.0
            else:
                score = 2.0 + near(c.xy)
            score += 0.02 * float(np.linalg.norm(c.xy - scene.focus)) + float(scene.rng.uniform(0, 1.5))
            out.append((score, c))
    if not out:
        if kind == "vehicle":
            what = {"at_junction": "no lane ends at a junction", "at_crosswalk": "no crosswalk crosses a lane"}[rel]
            raise PlanError(f"no {rel[3:]} on {g.source} for a vehicle to wait at ({what})")
        raise PlanError(f"no sidewalk or crosswalk on {g.source} for a pedestrian to wait on")
    return out


def _stop_lines(g: LaneGraph, lane: str, rel: str) -> list[float]:
    """Stations on a driving lane where a waiting vehicle's front stops: before each crosswalk
    that crosses the lane or the first metres of the junction lanes after it (at_crosswalk; maps
    such as Argoverse 2 draw crosswalks inside the junction), or at the lane's end into a junction,
    moved back before a crosswalk that lies across its last metres (at_junction)."""
    lo = g.lanes[lane]
    bands = g.crosswalk_bands(lane)
    if rel == "at_crosswalk":
        ahead = [lo.length + min(a, 0.0) for nxt in lo.successors if g.lanes[nxt].is_intersection
                 for a, _ in g.crosswalk_bands(nxt) if a < 6.0]
        return [a for a, _ in bands] + ahead[:1]
    if kp.junction_distance(g, lane, lo.length) > 0.5:
        return []  # it does not end at a junction
    stop = lo.length
    for a, b in sorted(bands, reverse=True):
        if b > stop - 3.0 and a < stop:
            stop = a
    return [stop]


def _head(traj: Trajectory, n: int) -> Trajectory:
    return Trajectory(t=traj.t[:n], x=traj.x[:n], y=traj.y[:n], heading=traj.heading[:n], speed=traj.speed[:n])


def _static_pool(scene: Scene, kind: str, fp, rel: str, ref: ActorPlan | None) -> list[tuple[float, kp.Cursor]]:
    """(pre-score, start) for a static agent with no exact start: vehicles parked at the kerb (away
    from junctions), pedestrians on a sidewalk (a crossing's kerb where the map has none)."""
    g = scene.graph
    cands: list[tuple[float, kp.Cursor]] = []
    if kind == "vehicle":
        parking = g.kind_ids(("parking", "shoulder"))
        pool = []
        for lid in parking:
            lo = g.lanes[lid]
            for s in np.arange(4.0, lo.length - 4.0, 3.0):
                pool.append(kp.cursor_at(g, lid, float(s), 1, 0.0))
        if not pool:
            for c in kp.vehicle_candidates(g, step=3.0):
                if kp.side_lane(g, c.lane, 1, "right" if g.traffic == "right" else "left", same_only=True):
                    continue  # park in the kerb lane only
                d = kp._boundary_offset(g, c.lane, fp, "right" if g.traffic == "right" else "left")
                pool.append(kp.cursor_at(g, c.lane, c.s, 1, d))
        for c in pool:
            dj = kp.junction_distance(g, c.lane, c.s)
            s = 0.02 * float(np.linalg.norm(c.xy - scene.focus)) + (20.0 if dj < 12.0 else 0.0)
            s += _relation_prescore(scene, c, kind, rel, ref) + float(scene.rng.uniform(0, 1.5))
            cands.append((s, c))
    else:
        xwalk_ends = kp.crosswalk_ends(g)
        pool = kp.pedestrian_candidates(g)
        on_sidewalk = any(not c.at_crosswalk for c in pool)
        for c in pool:
            if c.at_crosswalk and on_sidewalk:
                continue  # a crossing's kerb only where the map has no sidewalks (Argoverse 2)
            s = 0.02 * float(np.linalg.norm(c.xy - scene.focus)) + (1.0 if g.lanes[c.lane].length < 10.0 else 0.0)
            if xwalk_ends and min(float(np.linalg.norm(c.xy - e[1])) for e in xwalk_ends) < 5.0:
                s += 3.0  # not on a crossing's landing, where a car would stop on the crossing
            s += _relation_prescore(scene, c, kind, rel, ref) + float(scene.rng.uniform(0, 1.5))
            cands.append((s, c))
    return cands


def _place_static(scene: Scene, agent: dict, fp, dep_plan):
    g = scene.graph
    kind = agent["type"]
    rel, of = _rel(agent)
    ref = scene.plans.get(of) if of else dep_plan
    direct = _relative_starts(scene, agent, fp, rel, ref)
    if direct:
        cands = [(0.5 * i, c) for i, c in enumerate(direct)]
    elif rel in agents.PLACE_RELATIONS:
        cands = _place_starts(scene, kind, fp, rel)
    else:
        _note_relation_fallback(scene, agent, rel, ref)
        cands = _static_pool(scene, kind, fp, rel, ref)
    cands.sort(key=lambda r: r[0])
    for s0, c in cands[: max(scene.cfg.candidates * 3, 30)]:
        ahead = np.array([math.cos(c.heading), math.sin(c.heading)])
        traj = curves.static_trajectory(np.array([c.xy, c.xy + ahead]), scene.cfg.duration, scene.cfg.dt)
        me = collisions.Body(agent["id"], kind, fp.length, fp.width, traj, movable=False)
        ok = True
        for other in scene.plans.values():
            if frozenset((me.id, other.id)) in scene.exempt:
                continue
            if collisions.pair_collision(me, _body(other), margin=1.0 if kind == "vehicle" else 0.3) is not None:
                ok = False
                break
        if ok:
            rec = [{"type": "start", "x": round(float(c.xy[0]), 3), "y": round(float(c.xy[1]), 3),
                    "heading": round(float(c.heading), 4), "lane": c.lane}]
            return traj, rec
    raise PlanError(f"actor {agent['id']} ({_what(agent)}): no free place on {g.source} to put it")


def _shadow(scene: Scene, agent: dict, answer: dict, fp, target: ActorPlan, key: dict):
    """Follow / walk with / chase: the actor moves along the target's own path, `ahead` metres from
    it (negative = behind) and `lateral` metres to its left; a chase closes the gap over time."""
    g = scene.graph
    tr = target.trajectory
    kind = agent["type"]
    ahead = float(key.get("ahead", -12.0 if kind == "vehicle" else -2.0))
    lateral = float(key.get("lateral", 0.0))
    if kind == "vehicle" and ahead < 0:
        ahead = -max(-ahead, (target.length + fp.length) / 2 + 4.0)
    if kind == "pedestrian" and ahead < 0:
        ahead = -max(-ahead, 1.0)
    xy = tr.xy
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s_t = np.concatenate([[0.0], np.cumsum(seg)])
    # The target's path, preceded by the way behind its start (along its lane for vehicles).
    back_len = max(-ahead, 0.0) + 5.0
    behind = _behind(g, target, back_len, kind)
    path = np.concatenate([behind, xy])
    keep = np.concatenate([[True], np.linalg.norm(np.diff(path, axis=0), axis=1) > 1e-6])
    path = path[keep]
    cum = geo.arc_length(path)
    offset0 = geo.length(geo.as_polyline(np.concatenate([behind, xy[:1]])))
    gap = np.full(len(tr.t), ahead)
    if int(answer["speed_change"]) > 0 and ahead < 0:
        close = -(1.0 if kind == "pedestrian" else (target.length + fp.length) / 2 + 2.0)
        gap = ahead + (close - ahead) * np.clip(tr.t / max(tr.t[-1] * 0.8, 1e-6), 0, 1)
    s_f = np.clip(s_t + offset0 + gap, 0.0, cum[-1])
    s_f = np.maximum.accumulate(s_f)
    x = np.interp(s_f, cum, path[:, 0])
    y = np.interp(s_f, cum, path[:, 1])
    h_path = np.unwrap(geo.headings(path))
    h = np.interp(s_f, cum, h_path)
    # Where the target stands still its own heading is better than the path's last segment.
    x = x - np.sin(h) * lateral
    y = y + np.cos(h) * lateral
    speed = np.maximum(np.gradient(s_f, tr.t), 0.0) if len(tr.t) > 1 else np.zeros_like(s_f)
    traj = Trajectory(t=tr.t.copy(), x=x, y=y, heading=geo.wrap_angle(h), speed=speed)
    if abs(lateral) < 1.5 and abs(ahead) < 1.5 or agent["movement"] in ("walk_sidewalk",) and target.kind == "pedestrian":
        scene.exempt.add(frozenset((agent["id"], target.id)))
    rec = [{"type": "start", "x": round(float(x[0]), 3), "y": round(float(y[0]), 3), "heading": round(float(h[0]), 4),
            "lane": None},
           {**key, "ahead": round(ahead, 3), "x": round(float(x[-1]), 3), "y": round(float(y[-1]), 3),
            "heading": round(float(geo.wrap_angle(h[-1])), 4), "lane": None}]
    return traj, rec


def _behind(g: LaneGraph, target: ActorPlan, length: float, kind: str) -> np.ndarray:
    tr = target.trajectory
    x0 = np.array([tr.x[0], tr.y[0]])
    h0 = float(tr.heading[0])
    lane = target.keypoints[0].get("lane") if target.keypoints else None
    if kind == "vehicle" and lane in g.lanes and g.lanes[lane].kind in DRIVABLE:
        s0 = g.frenet(lane, x0)[0]
        cur = kp.cursor_at(g, lane, s0, 1, 0.0)
        back = replace(cur, sign=-1, heading=float(geo.wrap_angle(cur.heading + math.pi)))
        pts, _, walked = kp.walk(g, back, length, "vehicle")
        if walked >= length - 0.5 and pts:
            arr = np.array([p for p, _ in pts][::-1])
            return np.concatenate([arr, x0[None]])[:-1]
    fwd = np.array([math.cos(h0), math.sin(h0)])
    n = max(int(length / 1.0), 2)
    return np.array([x0 - fwd * length * (1 - k / n) for k in range(n)])


# ------------------------------------------------------------------------------------ one scene

def _waits_off_junction(graph: LaneGraph):
    """collisions.resolve's wait_ok: a re-timed vehicle does not stand still with its body in a
    junction (where it blocks the cross traffic it waits for) or on a crosswalk; pedestrians may
    wait anywhere."""
    def ok(body, traj) -> bool:
        if body.kind != "vehicle":
            return True
        still = np.asarray(traj.speed) < 0.3
        still[0] = False  # a start at rest is where the plan put it
        if not still.any():
            return True
        h = np.asarray(traj.heading)[still]
        fwd = np.stack([np.cos(h), np.sin(h)], -1) * (body.length / 2)
        centre = np.stack([traj.x[still], traj.y[still]], -1)
        ends = np.concatenate([centre + fwd, centre, centre - fwd])
        return not (np.any(graph.in_area(ends, "junction")) or np.any(graph.in_area(ends, "crosswalk")))

    return ok


def _resolve_collisions(scene: Scene, plans: list[ActorPlan], schedule: list[list[str]]) -> list[dict]:
    stage_of = {aid: k for k, st in enumerate(schedule) for aid in st}
    pr = {}
    for p in plans:
        pr[p.id] = stage_of.get(p.id, 0) + (0.5 if p.depend and p.depend[0] else 0.0) + \
            (0.2 if p.movement in ("turn_left", "turn_right", "u_turn", "lane_change_left", "lane_change_right",
                                   "lane_change") else 0.0)
        if p.kind == "pedestrian":
            pr[p.id] -= 1.0  # vehicles give way to pedestrians
    bodies = [_body(p) for p in plans]
    bodies, log, unresolved = collisions.resolve(bodies, pr, scene.exempt, wait_ok=_waits_off_junction(scene.graph))
    by_id = {b.id: b for b in bodies}
    for p in plans:
        p.trajectory = by_id[p.id].traj
    for c in unresolved:
        scene.notes.append(f"unresolved collision between {c.a} and {c.b} from t={c.t_first:.1f}s to {c.t_last:.1f}s")
    return log


async def plan_one(llm, instruction: str, graph: LaneGraph, spec: str, seed: int, cfg: PlanConfig,
                   summary: str | None = None, planner_name: str = "offline") -> ScenePlan:
    """Plan one instruction. Start poses are drawn at random among the good ones; when an actor finds
    every start taken by actors placed before it (a crowded compound scene), the scene is drawn again
    (up to cfg.placement_retries times, deterministic per seed) and the plan's notes say so."""
    t0 = time.perf_counter()
    summary = summary or map_summary(graph)
    failures: list[str] = []
    for attempt in range(cfg.placement_retries + 1):
        try:
            plan = await _plan_attempt(llm, instruction, graph, spec, seed, cfg, summary, planner_name, attempt, t0)
        except PlacementError as e:
            failures.append(str(e))
            continue
        if failures:
            plan.notes.insert(0, f"start poses drawn {attempt + 1} times: earlier draws failed ({'; '.join(failures)})")
        return plan
    n = len(failures)
    raise PlacementError(f"{failures[-1]} ({n} draw{'s' if n > 1 else ''} of the start poses tried)")


async def _plan_attempt(llm, instruction: str, graph: LaneGraph, spec: str, seed: int, cfg: PlanConfig,
                        summary: str, planner_name: str, attempt: int, t0: float) -> ScenePlan:
    """One draw of the scene; planning_seconds counts from t0 (the first draw's start)."""
    entropy = [int(seed), _stable_hash(instruction)] + ([attempt] if attempt else [])  # attempt 0: as before
    rng = np.random.default_rng(np.random.SeedSequence(entropy))
    box: dict[str, Scene] = {}

    def begin(oracle_answer):
        scene = Scene(graph, cfg, rng, oracle_answer)
        b = graph.bounds()
        scene.focus = np.array([(b[0] + b[2]) / 2, (b[1] + b[3]) / 2])
        for it in oracle_answer["interactions"]:
            scene.exempt.add(frozenset(it["actors"]))  # meant to touch
        box["scene"] = scene
        return (lambda agent, answer: realise(scene, agent, answer)), summarise

    run = await agents.run_agents(llm, instruction, summary, begin)
    scene, oracle_answer, answers = box["scene"], run.oracle, run.answers
    order = [a["id"] for a in oracle_answer["agents"]]
    plans = [scene.plans[i] for i in order]
    log = _resolve_collisions(scene, plans, oracle_answer["schedule"]) if cfg.resolve_collisions else []
    notes = list(scene.notes)
    extra_notes = getattr(llm, "notes", {}).get(instruction, []) if isinstance(getattr(llm, "notes", None), dict) else []
    plan = ScenePlan(
        instruction=instruction, map=spec, dt=cfg.dt, actors=plans,
        interactions=[{"type": it["type"], "actors": list(it["actors"])} for it in oracle_answer["interactions"]],
        schedule=[list(s) for s in oracle_answer["schedule"]], notes=extra_notes + notes, seed=int(seed),
        extra={"planner": planner_name, "retimed": log, "planning_seconds": round(time.perf_counter() - t0, 4),
               "answers": {"oracle": oracle_answer, "actors": answers}},
    )
    return plan


def _stable_hash(text: str) -> int:
    h = 2166136261
    for ch in text.encode():
        h = ((h ^ ch) * 16777619) & 0xFFFFFFFF
    return h


# ---------------------------------------------------------------------------------- public API

def _client(llm):
    """An object with complete_json: the given one, a client for an LLMConfig, or the offline planner."""
    from .llm import LLMClient, LLMConfig

    if llm is None or llm == "auto":
        cfg = LLMConfig.from_env()
        return (LLMClient(cfg), cfg.model or "llm") if cfg.configured else (OfflineLLM(), "offline")
    if llm == "offline":
        return OfflineLLM(), "offline"
    if llm == "openai":
        cfg = LLMConfig.from_env()
        if not cfg.configured:
            raise LLMError("--llm openai needs a server: set CHATDYN_LLM_BASE_URL (and CHATDYN_LLM_MODEL)")
        return LLMClient(cfg), cfg.model or "llm"
    if isinstance(llm, LLMConfig):
        if not llm.configured:
            return OfflineLLM(), "offline"
        return LLMClient(llm), llm.model or "llm"
    if hasattr(llm, "complete_json"):
        return llm, getattr(llm, "name", type(llm).__name__)
    raise ChatDynError(f"llm must be None, 'offline', 'openai', an LLMConfig or a client, not {llm!r}")


async def plan_scenes_async(instructions: list[str], map_spec: str, *, seed: int = 0, llm=None,
                            duration: float = DEFAULT_DURATION, config: PlanConfig | None = None,
                            graph: LaneGraph | None = None) -> list[ScenePlan | PlanFailure]:
    if isinstance(instructions, str):
        raise ChatDynError("plan_scenes takes a list of instructions (use plan_scene for one)")
    cfg = config or PlanConfig(duration=float(duration))
    if cfg.duration <= 0 or cfg.duration > 120:
        raise ChatDynError(f"duration must be in (0, 120] seconds, got {cfg.duration}")
    if isinstance(map_spec, LaneGraph):  # a loaded map given in place of its spec
        graph, map_spec = graph or map_spec, map_spec.source
    graph = graph or load_map(map_spec)
    summary = map_summary(graph)
    client, name = _client(llm)
    owned = client is not llm

    async def one(i, text):
        t0 = time.perf_counter()
        try:
            return await plan_one(client, text, graph, map_spec, seed + i, cfg, summary, name)
        except LLMError as e:
            return PlanFailure(text, str(e), "LLMError", time.perf_counter() - t0)
        except ChatDynError as e:
            return PlanFailure(text, str(e), type(e).__name__, time.perf_counter() - t0)

    try:
        return list(await asyncio.gather(*(one(i, t) for i, t in enumerate(instructions))))
    finally:
        if owned and hasattr(client, "aclose"):
            await client.aclose()


def run_sync(coro):
    """asyncio.run, also from inside a running event loop (a notebook): then in a helper thread."""
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        return asyncio.run(coro)
    box: dict = {}

    def target():
        try:
            box["r"] = asyncio.run(coro)
        except BaseException as e:  # re-raised in the caller's thread
            box["e"] = e

    th = threading.Thread(target=target)
    th.start()
    th.join()
    if "e" in box:
        raise box["e"]
    return box["r"]


def plan_scenes(instructions: list[str], map_spec: str, *, seed: int = 0, llm=None,
                duration: float = DEFAULT_DURATION, config: PlanConfig | None = None) -> list[ScenePlan | PlanFailure]:
    """Plan many instructions on one map; results in order, a PlanFailure where one cannot be planned.
    Scene i uses seed + i."""
    return run_sync(plan_scenes_async(list(instructions), map_spec, seed=seed, llm=llm, duration=duration, config=config))


def plan_scene(instruction: str, map_spec: str, *, seed: int = 0, llm=None, duration: float = DEFAULT_DURATION,
               config: PlanConfig | None = None) -> ScenePlan:
    """Plan one instruction; raises PlanError (or LLMError) with the reason when it cannot."""
    res = plan_scenes([instruction], map_spec, seed=seed, llm=llm, duration=duration, config=config)[0]
    if isinstance(res, PlanFailure):
        raise (LLMError if res.kind == "LLMError" else PlanError)(res.error)
    return res

"""The three keypoint tools on the lane graph, and the initial placement of every agent.

A keypoint list (from the oracle/actor answers) is resolved against a start pose into waypoints:

- type 0, map-based: `position` (front | left | right) picks the lane relative to the previous
  keypoint, `line` (centerline | boundary) where on it, `direction` (straight | left | right) which
  way to go at the next junction, `distance` how far along it afterwards;
- type 1, lane relation to the previous keypoint: opposite_direction_adjacent, same_direction_adjacent
  (`side`), adjacent_straight / adjacent_left_turn / adjacent_right_turn, different_type_adjacent,
  opposite_boundary, each with a `distance` along the new lane;
- type 2, agent-based: the start or end `point` of the agent depended on, shifted by `ahead` /
  `lateral` in that agent's frame (`trajectory` is handled by the planner: the whole path is shadowed).

Waypoints follow lane centerlines every few metres (with the lane heading as tangent), so the Bézier
interpolation in curves.py stays on the lanes and only the transitions (lane changes, pull-overs,
crossings) are free curves.

Placement tries start poses on the map that fit the movement (a left-turner in a lane that has a
left-turn successor ahead; the overtaker behind the overtaken in its lane; pedestrians on sidewalks or
at crosswalk ends), scores them, resolves the keypoints from the best few and keeps the best feasible
one. Nothing random is unseeded: the rng comes from the scene seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from .. import geometry as geo
from ..errors import PlanError
from ..map.graph import DRIVING, LaneGraph

WAYPOINT_STEP = 3.0  # m between lane-following waypoints
KEEP_RIGHT = 0.6  # m pedestrians walk right of the sidewalk centerline
VEHICLE_KERB_MARGIN = 0.25  # m between a pulled-over vehicle's side and the lane edge
TURN_DIRS = {"left": "left", "right": "right", "straight": "straight"}


@dataclass
class Cursor:
    """Where the previous keypoint left the agent: on `lane` at station `s`, moving with (+1) or
    against (-1) the lane direction, `d` metres left of its own direction of travel."""

    lane: str | None
    s: float
    sign: int
    xy: np.ndarray
    heading: float
    d: float = 0.0
    at_crosswalk: bool = False


@dataclass
class Resolved:
    points: list  # [(xy, heading)] after the start, in order
    records: list  # one dict per keypoint: type, x, y, heading, lane (+ the answer's fields)
    stop: bool
    cursor: Cursor
    jumps: float = 0.0  # metres travelled off-lane to reach agent-based points (placement quality)


@dataclass
class Dependency:
    """What an actor may use of the agent it depends on."""

    id: str
    kind: str  # vehicle | pedestrian
    start_xy: np.ndarray
    start_heading: float
    end_xy: np.ndarray
    end_heading: float
    length: float = 4.5
    width: float = 1.8


@dataclass
class Footprint:
    kind: str
    length: float
    width: float


def _fail(actor: str, what: str, msg: str) -> PlanError:
    return PlanError(f"actor {actor} ({what}): {msg}")


# ------------------------------------------------------------------------------------------ lanes

def _allowed(kind: str) -> tuple:
    return DRIVING if kind == "vehicle" else ("sidewalk", "crosswalk")


def _pose(graph: LaneGraph, lane: str, s: float, sign: int, d_actor: float = 0.0):
    s = min(max(float(s), 0.0), float(graph.lanes[lane].length))  # scalar clamp: np.clip costs ~4 us a call
    xy, h = graph.to_xy(lane, s, d_actor * sign)
    return np.asarray(xy, float), geo.wrap_angle(h if sign > 0 else h + math.pi)


def cursor_at(graph: LaneGraph, lane: str, s: float, sign: int = 1, d: float = 0.0) -> Cursor:
    xy, h = _pose(graph, lane, s, sign, d)
    return Cursor(lane, float(np.clip(s, 0, graph.lanes[lane].length)), sign, xy, h, d)


def _next_lanes(graph: LaneGraph, lane: str, sign: int, kind: str) -> list[tuple[str, int]]:
    """Lanes that continue `lane` in the direction of travel, with the sign on each."""
    lo = graph.lanes[lane]
    allowed = _allowed(kind)
    nxt = lo.successors if sign > 0 else lo.predecessors
    out = [(x, sign) for x in nxt if graph.lanes[x].kind in allowed]
    if not out and kind == "pedestrian" and lo.kind == "sidewalk":
        # Sidewalk pieces meet end to end without links: continue on the one that touches this end.
        end = lo.centerline[-1] if sign > 0 else lo.centerline[0]
        best = None
        for lid in graph.kind_ids("sidewalk"):
            if lid == lane:
                continue
            c = graph.lanes[lid].centerline
            for e, sg in ((c[0], 1), (c[-1], -1)):
                dist = float(np.linalg.norm(e - end))
                if dist < 1.5 and (best is None or dist < best[0]):
                    best = (dist, lid, sg)
        if best:
            out = [(best[1], best[2])]
    return out


def _prefer(graph: LaneGraph, options: list[tuple[str, int]], goal_route: set | None = None) -> tuple[str, int] | None:
    if not options:
        return None
    if goal_route:
        for o in options:
            if o[0] in goal_route:
                return o
    rank = {"straight": 0, None: 1, "right": 2, "left": 3, "uturn": 4}
    return sorted(options, key=lambda o: (rank.get(graph.lanes[o[0]].turn, 5), o[0]))[0]


def _turn_route(graph: LaneGraph, lane: str, turn: str, kind: str, max_depth: int = 4) -> list[str] | None:
    """Lanes from after `lane` up to and including the first lane that turns `turn` (BFS, nearest)."""
    frontier = [[lane]]
    seen = {lane}
    for _ in range(max_depth):
        nxt = []
        for path in frontier:
            for s in sorted(graph.lanes[path[-1]].successors):
                if s in seen or graph.lanes[s].kind not in _allowed(kind):
                    continue
                seen.add(s)
                p = path + [s]
                lo = graph.lanes[s]
                branching = len(graph.lanes[path[-1]].successors) > 1 or lo.is_intersection
                if lo.turn == turn and (turn != "straight" or branching):
                    return p[1:]
                nxt.append(p)
        frontier = nxt
    return None


def _sample(graph, lane, s0, s1, sign, d_actor, step=WAYPOINT_STEP):
    """Waypoints on a lane from station s0 to s1 (excluding s0), in the direction of travel."""
    dist = abs(s1 - s0)
    n = max(1, int(math.ceil(dist / step)))
    out = []
    for k in range(1, n + 1):
        s = s0 + (s1 - s0) * k / n
        out.append(_pose(graph, lane, s, sign, d_actor))
    return out


def walk(graph: LaneGraph, cur: Cursor, distance: float, kind: str, turn: str | None = None,
         goal_route: set | None = None, actor: str = "?", what: str = "?") -> tuple[list, Cursor, float]:
    """Follow lanes from the cursor; with `turn`, take that turn at the next junction and go
    `distance` beyond it. Returns (waypoints, new cursor, metres actually walked after the turn)."""
    if cur.lane is None:
        raise _fail(actor, what, "cannot follow a lane from a point off the lane map")
    pts = []
    lane, s, sign = cur.lane, cur.s, cur.sign
    route: list[str] = []
    if turn and turn != "straight":
        if sign < 0:
            raise _fail(actor, what, f"cannot turn {turn} while driving against the direction of lane {lane}")
        route = _turn_route(graph, lane, turn, kind) or []
        if not route:
            raise _fail(actor, what, f"no {turn}-turn successor ahead of lane {lane} on {graph.source}")
    remaining = float(max(distance, 0.0))
    walked = 0.0
    turn_lane = route[-1] if route else None  # the distance counts from the end of the turn
    for _ in range(64):
        L = graph.lanes[lane].length
        end = L if sign > 0 else 0.0
        avail = abs(end - s)
        counting = not route and lane != turn_lane
        if counting and remaining <= avail + 1e-9:
            s1 = s + sign * remaining
            if remaining > 1e-6:
                pts += _sample(graph, lane, s, s1, sign, cur.d)
            walked += remaining
            s = s1
            break
        if avail > 1e-6:
            pts += _sample(graph, lane, s, end, sign, cur.d)
        if counting:
            remaining -= avail
            walked += avail
        if lane == turn_lane:
            turn_lane = None
        if route:
            nxt = (route.pop(0), 1)
        else:
            nxt = _prefer(graph, _next_lanes(graph, lane, sign, kind), goal_route)
        if nxt is None:
            s = end
            break
        lane, sign = nxt
        s = 0.0 if sign > 0 else graph.lanes[lane].length
    xy, h = _pose(graph, lane, s, sign, cur.d)
    return pts, Cursor(lane, s, sign, xy, h, cur.d), walked


def side_lane(graph: LaneGraph, lane: str, sign: int, side: str, kinds=DRIVING, same_only=False,
              xy=None) -> tuple[str, int] | None:
    """The lane on the actor's `side`: a same-direction neighbour, else (toward the centre of the
    road) the adjacent lane of the other direction."""
    lane_side = side if sign > 0 else ("left" if side == "right" else "right")
    nb = graph.neighbor(lane, lane_side)
    if nb is not None and graph.lanes[nb].kind in kinds:
        return nb, sign
    if same_only:
        return None
    toward_opposite = "left" if graph.traffic == "right" else "right"
    if lane_side == toward_opposite:
        opp = [o for o in graph.lanes[lane].opposite if graph.lanes[o].kind in kinds]
        if opp:
            if xy is not None and len(opp) > 1:
                opp.sort(key=lambda o: graph.match(o, xy).distance)
            return opp[0], -sign
    return None


def kerb_lane(graph: LaneGraph, lane: str, sign: int, side: str) -> str | None:
    """A shoulder or parking lane next to the lane on the actor's `side` (pull-over target)."""
    lane_side = side if sign > 0 else ("left" if side == "right" else "right")
    nb = graph.neighbor(lane, lane_side)
    if nb is not None and graph.lanes[nb].kind in ("shoulder", "parking"):
        return nb
    return None


def _transition(graph, cur: Cursor, lane: str, sign: int, distance: float, d_actor: float = 0.0) -> Cursor:
    s_proj = graph.frenet(lane, cur.xy)[0]
    s = s_proj + sign * max(distance, 0.0)
    s = float(np.clip(s, 0.0, graph.lanes[lane].length))
    xy, h = _pose(graph, lane, s, sign, d_actor)
    return Cursor(lane, s, sign, xy, h, d_actor)


def _boundary_offset(graph, lane: str, fp: Footprint, side: str) -> float:
    w = graph.lanes[lane].width
    off = max(w / 2 - fp.width / 2 - VEHICLE_KERB_MARGIN, 0.0)
    return off if side == "left" else -off


def _chain(graph, cur: Cursor, kind: str, length: float = 160.0, goal: str | None = None) -> tuple[np.ndarray, list]:
    """Forward polyline along the lanes from the cursor (toward `goal` when reachable)."""
    goal_route = None
    if goal is not None and cur.sign > 0 and cur.lane is not None:
        r = graph.route(cur.lane, goal)
        goal_route = set(r) if r else None
    pts, _, _ = walk(graph, replace(cur, d=0.0), length, kind, goal_route=goal_route)
    poly = [cur.xy] + [p for p, _ in pts]
    hs = [cur.heading] + [h for _, h in pts]
    return geo.as_polyline(poly), hs


def connect(graph, cur: Cursor, target_xy, target_heading, kind: str, target_lane: str | None = None):
    """Waypoints from the cursor to a target point: along the lanes while the target lies ahead in
    (or beside) them, then a smooth transition; direct for pedestrians. Returns (points, jump)."""
    target_xy = np.asarray(target_xy, float)
    if kind == "pedestrian" or cur.lane is None:
        return [(target_xy, target_heading)], float(np.linalg.norm(target_xy - cur.xy))
    poly, hs = _chain(graph, cur, kind, goal=target_lane)
    if len(poly) < 2:
        return [(target_xy, target_heading)], float(np.linalg.norm(target_xy - cur.xy))
    s_t, d_t, _ = geo.project(poly, target_xy)
    total = geo.length(poly)
    if s_t < 0.5 or s_t > total + 5.0:
        return [(target_xy, target_heading)], float(np.linalg.norm(target_xy - cur.xy))
    lc = float(np.clip(4.0 * abs(d_t), 6.0, 14.0)) if abs(d_t) > 0.2 else 0.0
    s_end = max(s_t - lc, 0.0)
    cum = geo.arc_length(poly)
    out = []
    k = 1
    while k < len(poly) and cum[k] < s_end - 0.5:
        out.append((poly[k], hs[k]))
        k += 1
    if lc > 0 and s_end > 0.5:
        xy_e, h_e = geo.point_at(poly, s_end)
        out.append((np.asarray(xy_e), h_e))
    out.append((target_xy, target_heading))
    jump = abs(d_t) if abs(d_t) <= 4.5 else float(np.linalg.norm(target_xy - cur.xy))
    return out, jump


# --------------------------------------------------------------------------------------- resolver

def resolve(graph: LaneGraph, start: Cursor, keypoints: list[dict], kind: str, fp: Footprint,
            dep: Dependency | None = None, actor: str = "?", what: str = "?") -> Resolved:
    """Resolve a keypoint list from a start cursor into waypoints (see module doc)."""
    cur = start
    pts: list = []
    records: list = []
    stop = False
    jumps = 0.0
    for i, kp in enumerate(keypoints):
        t = int(kp.get("type", -1))
        new_pts: list = []
        if t == 0:
            new_pts, cur = _type0(graph, cur, kp, kind, fp, actor, what)
        elif t == 1:
            new_pts, cur = _type1(graph, cur, kp, kind, fp, actor, what)
        elif t == 2:
            if dep is None:
                raise _fail(actor, what, f"keypoint {i} is agent-based (type 2) but the actor depends on no agent")
            point = kp.get("point", "end")
            if point == "trajectory":
                raise _fail(actor, what, "a 'trajectory' keypoint must be the only keypoint (it shadows the other agent)")
            base_xy = dep.start_xy if point == "start" else dep.end_xy
            base_h = dep.start_heading if point == "start" else dep.end_heading
            fwd = np.array([math.cos(base_h), math.sin(base_h)])
            left = np.array([-fwd[1], fwd[0]])
            p = base_xy + float(kp.get("ahead", 0.0)) * fwd + float(kp.get("lateral", 0.0)) * left
            if kind == "vehicle":
                ref_h = base_h if dep.kind == "vehicle" else cur.heading
                m = graph.nearest_lane(p, ref_h, kinds=DRIVING)
                lane_obj = graph.lanes[m.lane]
                s = float(np.clip(m.s, 0.0, lane_obj.length))
                nxt = keypoints[i + 1] if i + 1 < len(keypoints) else {}
                turn_next = (nxt.get("type") == 0 and nxt.get("direction") in ("left", "right")) or \
                    (nxt.get("type") == 1 and str(nxt.get("relation", "")).startswith("adjacent_"))
                if lane_obj.is_intersection and turn_next and lane_obj.predecessors:
                    # The turn that follows must start before the junction: stop short of it.
                    pre = graph.lanes[lane_obj.predecessors[0]]
                    m = replace(m, lane=pre.id, s=max(pre.length - 1.0, 0.0))
                    lane_obj, s = pre, max(pre.length - 1.0, 0.0)
                d_actor = 0.0
                if kp.get("line") == "boundary":
                    kl = kerb_lane(graph, m.lane, 1, "right" if graph.traffic == "right" else "left")
                    if kl is not None:
                        m2 = graph.match(kl, p)
                        target = cursor_at(graph, kl, m2.s, 1, 0.0)
                    else:
                        d_actor = _boundary_offset(graph, m.lane, fp, "right" if graph.traffic == "right" else "left")
                        target = cursor_at(graph, m.lane, s, 1, d_actor)
                else:
                    target = cursor_at(graph, m.lane, s, 1, 0.0)
                if kp.get("stop") and target.lane is not None:
                    # a vehicle stopping by someone on a corner: not in the junction, not on a crosswalk
                    lane_c, s_c = clear_stop(graph, target.lane, target.s, fp.length)
                    if (lane_c, s_c) != (target.lane, target.s):
                        target = cursor_at(graph, lane_c, s_c, 1, target.d)
                new_pts, jump = connect(graph, cur, target.xy, target.heading, kind, target.lane)
                jumps += jump
                cur = replace(target, d=0.0) if kp.get("line") != "boundary" else target
            else:
                heading = math.atan2(p[1] - cur.xy[1], p[0] - cur.xy[0]) if np.linalg.norm(p - cur.xy) > 0.1 else cur.heading
                new_pts = [(p, heading)]
                cur = _off_lane_cursor(graph, p, heading, kind)
        else:
            raise _fail(actor, what, f"keypoint {i} has unknown type {kp.get('type')!r} (expected 0, 1 or 2)")
        pts += new_pts
        if kp.get("stop"):
            stop = True
        records.append({**{k: v for k, v in kp.items()}, "x": round(float(cur.xy[0]), 3),
                        "y": round(float(cur.xy[1]), 3), "heading": round(float(cur.heading), 4),
                        "lane": cur.lane})
    return Resolved(pts, records, stop, cur, jumps)


def face_first_waypoint(cur: Cursor, points: list, min_turn: float = math.pi / 2) -> Cursor:
    """A pedestrian whose first waypoint lies more than `min_turn` off its start heading turns on the
    spot to face it, instead of walking the hairpin a Bezier start tangent would draw (an actor
    placed beside someone it walks back to; the executor's humanoid fell on such starts)."""
    if not points:
        return cur
    ahead = np.asarray(points[0][0], float) - cur.xy
    if np.linalg.norm(ahead) < 0.3:
        return cur
    h = math.atan2(ahead[1], ahead[0])
    if abs(geo.wrap_angle(h - cur.heading)) <= min_turn:
        return cur
    return replace(cur, heading=float(h))


def clear_stop(graph: LaneGraph, lane: str, s: float, length: float, margin: float = 0.5) -> tuple[str, float]:
    """The nearest (lane, station) to (lane, s) where a stopped vehicle of `length` stands off
    junction lanes and clear of crosswalks: a junction lane gives way to the end of the lane
    before it or the start of the lane after it (whichever is nearer), and a crosswalk under the
    vehicle moves it to just before or just after the crosswalk. Unchanged when nothing fits."""
    lo = graph.lanes[lane]
    half = length / 2 + margin
    if lo.is_intersection:
        here = np.asarray(graph.to_xy(lane, s)[0])
        opts = [(p, graph.lanes[p].length - half) for p in lo.predecessors if not graph.lanes[p].is_intersection]
        opts += [(q, half) for q in lo.successors if not graph.lanes[q].is_intersection]
        opts = [(x, st) for x, st in opts if 0.0 <= st <= graph.lanes[x].length]
        if not opts:
            return lane, s
        lane, s = min(opts, key=lambda o: float(np.linalg.norm(np.asarray(graph.to_xy(*o)[0]) - here)))
        lo = graph.lanes[lane]
    bands = graph.crosswalk_bands(lane)
    free = lambda st: half - margin <= st <= lo.length - (half - margin) and \
        all(st + half <= a or st - half >= b for a, b in bands)
    if free(s):
        return lane, s
    cands = [a - half for a, _ in bands] + [b + half for _, b in bands]
    cands = sorted((c for c in cands if free(c)), key=lambda c: abs(c - s))
    return (lane, float(cands[0])) if cands else (lane, s)


def _off_lane_cursor(graph, xy, heading, kind) -> Cursor:
    """A cursor for a free point: snapped to the nearest walkable lane for pedestrians."""
    kinds = _allowed(kind)
    try:
        m = graph.nearest_lane(xy, None, kinds=kinds)
    except Exception:
        return Cursor(None, 0.0, 1, np.asarray(xy, float), heading)
    lane = graph.lanes[m.lane]
    _, h_lane = geo.point_at(lane.centerline, float(np.clip(m.s, 0, lane.length)))
    sign = 1 if math.cos(heading - h_lane) >= 0 else -1
    if m.distance > lane.width:
        return Cursor(None, 0.0, sign, np.asarray(xy, float), heading)
    d_actor = m.d * sign
    return Cursor(m.lane, float(np.clip(m.s, 0, lane.length)), sign, np.asarray(xy, float), heading, d_actor)


def _type0(graph, cur: Cursor, kp: dict, kind: str, fp: Footprint, actor, what):
    pos = kp.get("position", "front")
    line = kp.get("line", "centerline")
    direction = kp.get("direction", "straight")
    dist = float(kp.get("distance", 20.0 if kind == "vehicle" else 10.0))
    if cur.lane is None:
        cur = _off_lane_cursor(graph, cur.xy, cur.heading, kind)
        if cur.lane is None:
            raise _fail(actor, what, "map-based keypoint from a point that is on no lane")
    pts: list = []
    kerb_side = "right" if graph.traffic == "right" else "left"
    if pos in ("left", "right"):
        if kind == "pedestrian":
            # Pedestrians: "left/right" shifts within the walkway.
            cur = replace(cur, d=cur.d + (1.0 if pos == "left" else -1.0))
        else:
            sl = side_lane(graph, cur.lane, cur.sign, pos, xy=cur.xy)
            if sl is None:
                raise _fail(actor, what, f"no lane to the {pos} of lane {cur.lane} on {graph.source}")
            lane, sign = sl
            trans = min(dist, 15.0) if direction == "straight" else 12.0
            nc = _transition(graph, cur, lane, sign, trans)
            pts.append((nc.xy, nc.heading))
            cur = nc
            dist = max(dist - trans, 0.0) if direction == "straight" else dist
    if direction in ("left", "right"):
        more, cur, _ = walk(graph, cur, dist, kind, turn=direction, actor=actor, what=what)
        pts += more
    elif dist > 0:
        more, cur, _ = walk(graph, cur, dist, kind, actor=actor, what=what)
        pts += more
    if line == "boundary" and kind == "vehicle":
        side = "left" if pos == "left" else kerb_side
        kl = kerb_lane(graph, cur.lane, cur.sign, side)
        if pts:
            pts.pop()  # the boundary point replaces the centerline one
        if kl is not None:
            nc = _transition(graph, cur, kl, cur.sign, 0.0)
        else:
            d_actor = _boundary_offset(graph, cur.lane, fp, side)
            xy, h = _pose(graph, cur.lane, cur.s, cur.sign, d_actor)
            nc = Cursor(cur.lane, cur.s, cur.sign, xy, h, d_actor)
        # Ease over to the kerb across the last stretch rather than at the point.
        if pts and np.linalg.norm(pts[-1][0] - nc.xy) < 6.0 and len(pts) > 1:
            pts.pop()
        pts.append((nc.xy, nc.heading))
        cur = nc
    return pts, cur


def _sides(side: str) -> tuple[str, ...]:
    """The sides a same-direction lane change may take: "either" tries left, then right."""
    return ("left", "right") if side == "either" else (side,)


def _type1(graph, cur: Cursor, kp: dict, kind: str, fp: Footprint, actor, what):
    rel = kp.get("relation")
    dist = float(kp.get("distance", 15.0 if kind == "vehicle" else 1.5))
    if rel == "opposite_boundary":
        return _cross(graph, cur, dist, kind, actor, what)
    if cur.lane is None:
        cur = _off_lane_cursor(graph, cur.xy, cur.heading, kind)
        if cur.lane is None:
            raise _fail(actor, what, f"lane relation '{rel}' from a point that is on no lane")
    if rel == "opposite_direction_adjacent":
        return _uturn(graph, cur, dist, kind, actor, what)
    if rel == "same_direction_adjacent":
        side = kp.get("side", "left")
        kinds = DRIVING if kind == "vehicle" else ("sidewalk",)
        sl = next((x for s in _sides(side) if (x := side_lane(graph, cur.lane, cur.sign, s, kinds=kinds,
                                                              same_only=True)) is not None), None)
        if sl is None:
            where = "beside" if side == "either" else f"to the {side} of"
            raise _fail(actor, what, f"no same-direction lane {where} lane {cur.lane} on {graph.source}")
        nc = _transition(graph, cur, sl[0], sl[1], max(dist, 12.0))
        return [(nc.xy, nc.heading)], nc
    if rel in ("adjacent_straight", "adjacent_left_turn", "adjacent_right_turn"):
        turn = {"adjacent_straight": "straight", "adjacent_left_turn": "left", "adjacent_right_turn": "right"}[rel]
        route = _turn_route(graph, cur.lane, turn, kind) if cur.sign > 0 else None
        if not route:
            word = "straight-on" if turn == "straight" else f"{turn}-turn"
            raise _fail(actor, what, f"no {word} successor connected to lane {cur.lane} on {graph.source}")
        pts = []
        lane, s = cur.lane, cur.s
        pts += _sample(graph, lane, s, graph.lanes[lane].length, 1, cur.d)
        for lid in route:
            pts += _sample(graph, lid, 0.0, graph.lanes[lid].length, 1, cur.d)
        c2 = cursor_at(graph, route[-1], graph.lanes[route[-1]].length, 1, cur.d)
        more, c2, _ = walk(graph, c2, dist, kind, actor=actor, what=what)
        return pts + more, c2
    if rel == "different_type_adjacent":
        if kind == "vehicle":
            side = "right" if graph.traffic == "right" else "left"
            kl = kerb_lane(graph, cur.lane, cur.sign, side)
            if kl is None:
                raise _fail(actor, what, f"no shoulder or parking lane next to lane {cur.lane} on {graph.source}")
            nc = _transition(graph, cur, kl, cur.sign, max(dist, 10.0))
            return [(nc.xy, nc.heading)], nc
        # pedestrians: sidewalk -> the nearest crosswalk end, anything else -> the nearest sidewalk
        here = graph.lanes[cur.lane].kind
        if here == "sidewalk":
            ends = crosswalk_ends(graph)
            if not ends:
                raise _fail(actor, what, f"no crosswalk on {graph.source}")
            best = min(ends, key=lambda e: float(np.linalg.norm(e[1] - cur.xy)))
            p = best[1]
            h = math.atan2(p[1] - cur.xy[1], p[0] - cur.xy[0])
            return [(p, h)], Cursor(best[0], best[2], best[3], p, best[4], 0.0, at_crosswalk=True)
        pts_near = graph.points_near(cur.xy, "sidewalk", radius=30.0)
        if not pts_near:
            raise _fail(actor, what, f"no sidewalk near ({cur.xy[0]:.1f}, {cur.xy[1]:.1f}) on {graph.source}")
        lid, p, hl = pts_near[0]
        h = math.atan2(p[1] - cur.xy[1], p[0] - cur.xy[0])
        return [(np.asarray(p), h)], _off_lane_cursor(graph, np.asarray(p), h, kind)
    raise _fail(actor, what, f"unknown lane relation {rel!r}")


def _uturn(graph, cur: Cursor, dist: float, kind: str, actor, what):
    if kind != "vehicle":
        h = geo.wrap_angle(cur.heading + math.pi)
        return [], replace(cur, sign=-cur.sign, heading=float(h))
    # Across every same-direction lane toward the centre, then into the first opposite lane.
    toward = "left" if graph.traffic == "right" else "right"
    lane, sign = cur.lane, cur.sign
    seen = 0
    while True:
        nb = side_lane(graph, lane, sign, toward, same_only=True)
        if nb is None or seen > 6:
            break
        lane, sign = nb
        seen += 1
    opp = side_lane(graph, lane, sign, toward, xy=cur.xy)
    if opp is None or opp[1] == sign:
        raise _fail(actor, what, f"no opposite-direction lane next to lane {cur.lane} on {graph.source} for a U-turn")
    olane = opp[0]
    osign = -opp[1]  # after turning round we travel with that lane, not against it
    s_o = graph.frenet(olane, cur.xy)[0]
    s_o = float(np.clip(s_o, 0.0, graph.lanes[olane].length))
    end_xy, end_h = _pose(graph, olane, s_o, osign)
    width = float(np.linalg.norm(end_xy - cur.xy))
    # A bulb: forward a little while drifting toward the kerb side, then a half circle, so the turn
    # radius is not limited to half the road width.
    fwd = np.array([math.cos(cur.heading), math.sin(cur.heading)])
    lateral = (end_xy - cur.xy)
    r = max(width / 2.0, 1.0)
    centre = cur.xy + lateral / 2 + fwd * 3.0
    pts = [(cur.xy + fwd * 3.0, cur.heading)]
    n = 6
    base = math.atan2(-(lateral[1]), -(lateral[0]))
    turn_sign = 1.0 if float(fwd[0] * lateral[1] - fwd[1] * lateral[0]) > 0 else -1.0
    for k in range(1, n):
        a = base + turn_sign * math.pi * k / n
        p = centre + r * np.array([math.cos(a), math.sin(a)])
        h = a + turn_sign * math.pi / 2
        pts.append((p, float(geo.wrap_angle(h))))
    s_start = s_o + osign * 3.0
    s_start = float(np.clip(s_start, 0.0, graph.lanes[olane].length))
    xy2, h2 = _pose(graph, olane, s_start, osign)
    pts.append((xy2, h2))
    c2 = Cursor(olane, s_start, osign, xy2, h2, 0.0)
    more, c2, _ = walk(graph, c2, dist, kind, actor=actor, what=what)
    return pts + more, c2


def crosswalk_ends(graph: LaneGraph):
    """(crosswalk id, point 1 m outside the end on the kerb, station, sign into the crosswalk, heading)."""
    out = []
    for lid in graph.kind_ids("crosswalk"):
        c = graph.lanes[lid].centerline
        L = graph.lanes[lid].length
        for end, s, sign in ((c[0], 0.0, 1), (c[-1], L, -1)):
            _, h = geo.point_at(c, s)
            h = h if sign > 0 else h + math.pi
            fwd = np.array([math.cos(h), math.sin(h)])
            out.append((lid, np.asarray(end) - fwd * 1.0, s, sign, float(geo.wrap_angle(h))))
    return out


def _cross(graph, cur: Cursor, dist: float, kind: str, actor, what):
    """To the far side of the road: along the crosswalk when starting at one, else straight across."""
    if cur.at_crosswalk and cur.lane is not None and graph.lanes[cur.lane].kind == "crosswalk":
        lane = graph.lanes[cur.lane]
        L = lane.length
        far_s = L if cur.sign > 0 else 0.0
        pts = _sample(graph, cur.lane, cur.s, far_s, cur.sign, 0.0, step=2.0)
        far_xy, h = _pose(graph, cur.lane, far_s, cur.sign)
        beyond = far_xy + np.array([math.cos(h), math.sin(h)]) * max(dist, 1.0)
        pts.append((beyond, h))
        return pts, _off_lane_cursor(graph, beyond, h, kind)
    try:
        m = graph.nearest_lane(cur.xy, None, kinds=DRIVING)
    except Exception as e:
        raise _fail(actor, what, f"no road to cross near ({cur.xy[0]:.1f}, {cur.xy[1]:.1f}) on {graph.source}") from e
    if m.distance > 12.0:
        raise _fail(actor, what, f"no road to cross near ({cur.xy[0]:.1f}, {cur.xy[1]:.1f}) on {graph.source}")
    # Standing right of the nearest lane, the far kerb is across the other direction's lanes;
    # standing left of it, the far kerb is that lane's own kerb.
    kerb_right = graph.traffic == "right"
    stand_right = m.d < 0
    far = graph.opposite_boundary(m.lane) if stand_right == kerb_right else _near_side_edge(graph, m.lane)
    s_f, _, _ = geo.project(far, cur.xy)
    q, hf = geo.from_frenet(far, float(np.clip(s_f, 0, geo.length(far))), 0.0)
    q = np.asarray(q)
    u = q - cur.xy
    n = float(np.linalg.norm(u))
    if n < 3.0:
        raise _fail(actor, what, f"no road to cross at ({cur.xy[0]:.1f}, {cur.xy[1]:.1f}) on {graph.source}")
    u /= n
    h = math.atan2(u[1], u[0])
    target = q + u * max(dist, 1.0)
    return [(target, h)], _off_lane_cursor(graph, target, h, kind)


def _near_side_edge(graph, lane_id: str) -> np.ndarray:
    """The road edge on the lane's right (the kerb of its own direction)."""
    toward = "right" if graph.traffic == "right" else "left"
    cur = lane_id
    while graph.neighbor(cur, toward):
        cur = graph.neighbor(cur, toward)
    lane = graph.lanes[cur]
    return (lane.right_boundary if toward == "right" else lane.left_boundary).copy()


# -------------------------------------------------------------------------------------- placement

@dataclass
class Candidate:
    cursor: Cursor
    score: float
    note: str = ""


def junction_distance(graph: LaneGraph, lane: str, s: float, max_depth: int = 4) -> float:
    """Metres from station s to the start of the next junction lane ahead (inf when none)."""
    lo = graph.lanes[lane]
    if lo.is_intersection:
        return 0.0
    d = lo.length - s
    cur = lane
    for _ in range(max_depth):
        succ = graph.lanes[cur].successors
        if not succ:
            return math.inf
        if any(graph.lanes[x].is_intersection for x in succ) or len(succ) > 1:
            return d
        cur = succ[0]
        d += graph.lanes[cur].length
    return math.inf


def vehicle_candidates(graph: LaneGraph, step: float = 2.5) -> list[Cursor]:
    out = []
    for lid in graph.kind_ids(DRIVING):
        lo = graph.lanes[lid]
        if lo.is_intersection or lo.length < 6.0:
            continue
        for s in np.arange(3.0, lo.length - 2.0, step):
            out.append(cursor_at(graph, lid, float(s), 1, 0.0))
    return out


def pedestrian_candidates(graph: LaneGraph, step: float = 1.5) -> list[Cursor]:
    out = []
    for lid in graph.kind_ids("sidewalk"):
        lo = graph.lanes[lid]
        off = min(KEEP_RIGHT, max(lo.width / 2 - 0.35, 0.0))
        for s in np.arange(0.75, max(lo.length - 0.5, 0.8), step):
            for sign in (1, -1):
                out.append(cursor_at(graph, lid, float(s), sign, -off))
    for lid, p, s, sign, h in crosswalk_ends(graph):
        out.append(Cursor(lid, s, sign, p, h, 0.0, at_crosswalk=True))
    return out


def lane_supports(graph: LaneGraph, cur: Cursor, keypoints: list[dict], kind: str, cache: dict) -> bool:
    """Cheap structural check of the first lane-changing keypoint from this start."""
    if kind != "vehicle" or cur.lane is None:
        return True
    for kp in keypoints:
        t = kp.get("type")
        key = None
        if t == 0 and kp.get("direction") in ("left", "right"):
            key = ("turn", cur.lane, kp["direction"])
            if key not in cache:
                cache[key] = _turn_route(graph, cur.lane, kp["direction"], kind) is not None
        elif t == 0 and kp.get("position") in ("left", "right"):
            key = ("side", cur.lane, kp["position"])
            if key not in cache:
                cache[key] = side_lane(graph, cur.lane, 1, kp["position"]) is not None
        elif t == 1 and kp.get("relation") == "same_direction_adjacent":
            side = kp.get("side", "left")
            key = ("same", cur.lane, side)
            if key not in cache:
                cache[key] = any(side_lane(graph, cur.lane, 1, s, same_only=True) is not None for s in _sides(side))
        elif t == 1 and kp.get("relation") == "opposite_direction_adjacent":
            key = ("opp", cur.lane)
            if key not in cache:
                lane, sign = cur.lane, 1
                for _ in range(6):
                    nb = side_lane(graph, lane, sign, "left" if graph.traffic == "right" else "right", same_only=True)
                    if nb is None:
                        break
                    lane, sign = nb
                cache[key] = bool(graph.lanes[lane].opposite)
        elif t == 1 and kp.get("relation") in ("adjacent_left_turn", "adjacent_right_turn", "adjacent_straight"):
            turn = {"adjacent_straight": "straight", "adjacent_left_turn": "left", "adjacent_right_turn": "right"}[kp["relation"]]
            key = ("turn1", cur.lane, turn)
            if key not in cache:
                cache[key] = _turn_route(graph, cur.lane, turn, kind, max_depth=1) is not None
        if key is not None:
            if not cache[key]:
                return False
            return True  # only the first structural keypoint is checked from the start lane
    return True


def shift_along(graph: LaneGraph, cur: Cursor, distance: float, kind: str) -> Cursor | None:
    """The cursor moved `distance` metres along (positive) or against (negative) its travel direction."""
    if cur.lane is None:
        fwd = np.array([math.cos(cur.heading), math.sin(cur.heading)])
        return replace(cur, xy=cur.xy + fwd * distance)
    if distance >= 0:
        _, c, walked = walk(graph, cur, distance, kind)
        return c if walked >= distance - 0.5 else None
    back = replace(cur, sign=-cur.sign, heading=float(geo.wrap_angle(cur.heading + math.pi)), d=-cur.d)
    _, c, walked = walk(graph, back, -distance, "vehicle" if kind == "vehicle" else kind)
    if walked < -distance - 0.5:
        return None
    return replace(c, sign=-c.sign, heading=float(geo.wrap_angle(c.heading + math.pi)), d=-c.d)

"""The lane graph G = (N, E): lane sections as nodes, typed relations as edges.

Every map source (procedural, OpenDRIVE, CommonRoad, Lanelet2, Argoverse 2, WOMD) produces a list of
`Lane` records with whatever topology the format stores; `LaneGraph.build` completes the rest
(headings, lengths, turn types, opposite-direction adjacency, crossings, sidewalk adjacency) the
same way for all of them, so the planner sees one graph whatever the input.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import numpy as np
import shapely
from scipy.spatial import cKDTree

from .. import geometry as geo
from ..errors import MapError

KINDS = ("driving", "bus", "biking", "shoulder", "parking", "crosswalk", "sidewalk")
DRIVING = ("driving", "bus")
DRIVABLE = ("driving", "bus", "shoulder", "parking")  # where a vehicle may legally be
WALKABLE = ("sidewalk", "crosswalk")
TURNS = ("straight", "left", "right", "uturn")


@dataclass
class Lane:
    """One lane section. Boundaries and centerline run in the direction of travel."""

    id: str
    kind: str
    centerline: np.ndarray
    left_boundary: np.ndarray
    right_boundary: np.ndarray
    successors: list[str] = field(default_factory=list)
    predecessors: list[str] = field(default_factory=list)
    left_neighbor: str | None = None  # same direction
    right_neighbor: str | None = None  # same direction
    opposite: list[str] = field(default_factory=list)  # adjacent lanes of the opposite direction
    crossings: list[str] = field(default_factory=list)  # crosswalk <-> driving lane
    sidewalks: list[str] = field(default_factory=list)  # sidewalk <-> driving lane
    speed_limit: float | None = None  # m/s
    turn: str | None = None  # filled by build() when the format does not say
    is_intersection: bool = False
    road: str | None = None
    width: float = 0.0
    length: float = 0.0
    heading: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def polygon(self) -> np.ndarray:
        return np.concatenate([self.left_boundary, self.right_boundary[::-1]])


@dataclass(frozen=True)
class LaneMatch:
    lane: str
    s: float
    d: float
    distance: float
    heading_error: float


def classify_turn(dheading: float) -> str:
    """Heading change (rad, CCW positive) -> turn type."""
    a = abs(dheading)
    if a < np.radians(30):
        return "straight"
    if a > np.radians(135):
        return "uturn"
    return "left" if dheading > 0 else "right"


class LaneGraph:
    """Lane graph with the queries the planner and executors use."""

    def __init__(self, lanes: dict[str, Lane], source: str, traffic: str = "right", meta=None):
        self.lanes = lanes
        self.source = source
        self.traffic = traffic
        self.meta = dict(meta or {})
        self._s_cum: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # lane id -> (centerline, arc length)
        self._index()

    # ------------------------------------------------------------------ build
    @classmethod
    def build(
        cls,
        lanes: list[Lane],
        source: str,
        traffic: str = "right",
        meta=None,
        infer_neighbors: bool = True,
    ) -> "LaneGraph":
        """Validate and complete raw lanes from any source into a graph."""
        by_id: dict[str, Lane] = {}
        for lane in lanes:
            if lane.id in by_id:
                raise MapError(source, "duplicate lane id", f"lane {lane.id}")
            if lane.kind not in KINDS:
                raise MapError(source, f"unknown lane kind {lane.kind!r}", f"lane {lane.id}")
            lane.left_boundary = geo.as_polyline(lane.left_boundary)
            lane.right_boundary = geo.as_polyline(lane.right_boundary)
            lane.centerline = geo.as_polyline(lane.centerline)
            if len(lane.centerline) < 2:
                lane.centerline = geo.mid_polyline(lane.left_boundary, lane.right_boundary)
            if len(lane.centerline) < 2 or len(lane.left_boundary) < 2 or len(lane.right_boundary) < 2:
                raise MapError(source, "lane geometry has fewer than 2 distinct points", f"lane {lane.id}")
            for arr in (lane.centerline, lane.left_boundary, lane.right_boundary):
                if not np.all(np.isfinite(arr)):
                    raise MapError(source, "non-finite coordinate", f"lane {lane.id}")
            lane.length = geo.length(lane.centerline)
            lane.heading = geo.headings(lane.centerline)
            if lane.width <= 0:
                n = 8
                lane.width = float(
                    np.mean(np.linalg.norm(geo.resample(lane.left_boundary, n=n) - geo.resample(lane.right_boundary, n=n), axis=1))
                )
            by_id[lane.id] = lane
        # Drop references to lanes the source did not provide (clipped maps), symmetrise links.
        for lane in by_id.values():
            lane.successors = _uniq(s for s in lane.successors if s in by_id and s != lane.id)
            lane.predecessors = _uniq(p for p in lane.predecessors if p in by_id and p != lane.id)
            for nb in ("left_neighbor", "right_neighbor"):
                if getattr(lane, nb) not in by_id:
                    setattr(lane, nb, None)
            lane.opposite = _uniq(o for o in lane.opposite if o in by_id)
        for lane in by_id.values():
            for s in lane.successors:
                if lane.id not in by_id[s].predecessors:
                    by_id[s].predecessors.append(lane.id)
            for p in lane.predecessors:
                if lane.id not in by_id[p].successors:
                    by_id[p].successors.append(lane.id)
            for o in lane.opposite:
                if lane.id not in by_id[o].opposite:
                    by_id[o].opposite.append(lane.id)
        graph = cls(by_id, source, traffic, meta)
        if infer_neighbors:
            graph._infer_adjacency()
        graph._infer_turns()
        graph._infer_crossings()
        return graph

    def _index(self):
        self.ids = list(self.lanes)
        self._id_index = {lid: i for i, lid in enumerate(self.ids)}
        self._areas: dict[str, object] = {}  # in_area's unions, built on first use
        self._crosswalk_bands: dict[str, list[tuple[float, float]]] = {}
        self._kind_trees: dict[str, tuple[cKDTree, np.ndarray, list[str]]] = {}
        pts, owner = [], []
        for i, lid in enumerate(self.ids):
            c = geo.resample(self.lanes[lid].centerline, step=0.5)
            pts.append(c)
            owner.append(np.full(len(c), i))
        self._pts = np.concatenate(pts) if pts else np.zeros((0, 2))
        self._owner = np.concatenate(owner) if owner else np.zeros(0, dtype=int)
        self._tree = cKDTree(self._pts) if len(self._pts) else None
        self._polys = [shapely.Polygon(self.lanes[lid].polygon).buffer(0) for lid in self.ids]
        self._poly_tree = shapely.STRtree(self._polys)
        drivable = [p for lid, p in zip(self.ids, self._polys) if self.lanes[lid].kind in DRIVABLE]
        # A morphological closing (grow 1 cm, shrink 1 cm) removes sub-millimetre seams between
        # roads (seen in CARLA Town01) without moving the kerbs.
        self._drivable = (shapely.union_all(drivable).buffer(0.01, join_style="mitre").buffer(-0.01, join_style="mitre")
                          if drivable else shapely.Polygon())
        shapely.prepare(self._drivable)

    def _infer_adjacency(self):
        """Same-direction neighbours and opposite-direction adjacency from shared boundaries."""
        tol = 0.6
        for lane in self.lanes.values():
            if lane.kind not in DRIVABLE + ("biking",):
                continue
            lmid = geo.resample(lane.left_boundary, n=5)
            for j in self._poly_tree.query(shapely.LineString(lane.left_boundary).buffer(tol)):
                other = self.lanes[self.ids[j]]
                if other.id == lane.id or other.kind not in DRIVABLE + ("biking",):
                    continue
                if other.id in lane.successors or other.id in lane.predecessors:
                    continue
                same = _boundary_match(lmid, other.right_boundary, tol)
                opp = _boundary_match(lmid, other.left_boundary[::-1], tol)
                if same and lane.left_neighbor is None and other.right_neighbor in (None, lane.id):
                    lane.left_neighbor, other.right_neighbor = other.id, lane.id
                elif opp and other.id not in lane.opposite:
                    lane.opposite.append(other.id)
                    other.opposite.append(lane.id)
            # Left-hand traffic has the opposite direction on the right: right edge against right edge.
            rmid = geo.resample(lane.right_boundary, n=5)
            for j in self._poly_tree.query(shapely.LineString(lane.right_boundary).buffer(tol)):
                other = self.lanes[self.ids[j]]
                if other.id == lane.id or other.kind not in DRIVABLE + ("biking",) or other.id in lane.opposite:
                    continue
                if other.id in lane.successors or other.id in lane.predecessors:
                    continue
                if _boundary_match(rmid, other.right_boundary[::-1], tol):
                    lane.opposite.append(other.id)
                    other.opposite.append(lane.id)

    def _infer_turns(self):
        for lane in self.lanes.values():
            if lane.turn in TURNS:
                continue
            branching = any(len(self.lanes[p].successors) > 1 for p in lane.predecessors)
            if lane.kind in DRIVING and (lane.is_intersection or branching):
                start = lane.heading[0]
                if lane.predecessors:
                    start = self.lanes[lane.predecessors[0]].heading[-1]
                lane.turn = classify_turn(float(geo.wrap_angle(lane.heading[-1] - start)))
            else:
                lane.turn = "straight"

    def _infer_crossings(self):
        for i, lid in enumerate(self.ids):
            lane = self.lanes[lid]
            if lane.kind == "crosswalk":
                for j in self._poly_tree.query(self._polys[i], predicate="intersects"):
                    other = self.lanes[self.ids[j]]
                    if other.kind in DRIVING and self._polys[i].intersection(self._polys[j]).area > 0.5:
                        _link(lane.crossings, other.id)
                        _link(other.crossings, lane.id)
            elif lane.kind == "sidewalk":
                for j in self._poly_tree.query(self._polys[i].buffer(1.0), predicate="intersects"):
                    other = self.lanes[self.ids[j]]
                    if other.kind in DRIVABLE + ("biking", "crosswalk"):
                        _link(lane.sidewalks, other.id)
                        _link(other.sidewalks, lane.id)

    # ---------------------------------------------------------------- queries
    def kind_ids(self, kinds) -> list[str]:
        kinds = (kinds,) if isinstance(kinds, str) else tuple(kinds)
        return [lid for lid in self.ids if self.lanes[lid].kind in kinds]

    def nearest_lane(self, xy, heading: float | None = None, kinds=DRIVING, max_heading_error=np.pi / 2) -> LaneMatch:
        """Closest lane of the given kinds whose direction agrees with `heading` (if given)."""
        xy = np.asarray(xy, dtype=np.float64)
        kinds = (kinds,) if isinstance(kinds, str) else tuple(kinds)
        if self._tree is None:
            raise MapError(self.source, "map has no lanes")
        k = min(len(self._pts), 64)
        best = None
        for radius_k in (k, len(self._pts)):
            _, idx = self._tree.query(xy, k=radius_k)
            idx = np.atleast_1d(idx)
            seen = set()
            for j in idx:
                lid = self.ids[self._owner[j]]
                if lid in seen or self.lanes[lid].kind not in kinds:
                    continue
                seen.add(lid)
                m = self.match(lid, xy, heading)
                if heading is not None and m.heading_error > max_heading_error:
                    continue
                inside = 0.0 if abs(m.d) <= self.lanes[lid].width / 2 else 1.0
                key = (m.distance + inside * 0.1 + 0.05 * m.heading_error, lid)
                if best is None or key < best[0]:
                    best = (key, m)
            if best is not None:
                return best[1]
        raise MapError(self.source, f"no lane of kind {'/'.join(kinds)} near ({xy[0]:.1f}, {xy[1]:.1f})")

    def match(self, lane_id: str, xy, heading: float | None = None) -> LaneMatch:
        lane = self.lanes[lane_id]
        s, d, dist = geo.project(lane.centerline, xy)
        s_c = float(np.clip(s, 0, lane.length))
        _, h = geo.point_at(lane.centerline, s_c)
        err = 0.0 if heading is None else float(abs(geo.wrap_angle(heading - h)))
        return LaneMatch(lane_id, s, d, dist, err)

    def frenet(self, lane_id: str, xy) -> tuple[float, float]:
        s, d, _ = geo.project(self.lanes[lane_id].centerline, xy)
        return s, d

    def to_xy(self, lane_id: str, s: float, d: float = 0.0) -> tuple[np.ndarray, float]:
        cl = self.lanes[lane_id].centerline
        return geo.from_frenet(cl, s, d, self._arc_length(lane_id, cl))

    def _arc_length(self, lane_id: str, centerline: np.ndarray) -> np.ndarray:
        """Cumulative arc length of a lane's centerline, cached while that array stays the lane's."""
        hit = self._s_cum.get(lane_id)
        if hit is None or hit[0] is not centerline:
            hit = self._s_cum[lane_id] = (centerline, geo.arc_length(centerline))
        return hit[1]

    def neighbor(self, lane_id: str, side: str) -> str | None:
        """Same-direction lane to the 'left' or 'right'."""
        lane = self.lanes[lane_id]
        return lane.left_neighbor if side == "left" else lane.right_neighbor

    def relative_lanes(self, xy, heading: float, where: str) -> list[str]:
        """Lanes to the left / right / front of a pose (driving lanes, nearest first).

        Left and right include the opposite direction beyond the last same-direction lane; front
        follows successors (all branches at the next junction)."""
        if where not in ("left", "right", "front"):
            raise ValueError(f"where must be left, right or front, not {where!r}")
        here = self.nearest_lane(xy, heading).lane
        if where == "front":
            return list(self.lanes[here].successors)
        out, cur = [], here
        while True:
            nb = self.neighbor(cur, where)
            if nb is None or nb in out:
                break
            out.append(nb)
            cur = nb
        toward_opposite = "left" if self.traffic == "right" else "right"
        if where == toward_opposite:
            out.extend(o for o in self.lanes[cur].opposite if o not in out)
        # Parking and shoulder strips are neighbours in the chain but not lanes to drive in.
        return [lid for lid in out if self.lanes[lid].kind in DRIVING]

    def successors_turning(self, lane_id: str, turn: str, max_depth: int = 4) -> list[str]:
        """Successor lanes (up to max_depth links ahead) whose turn type is `turn`, nearest first."""
        if turn not in TURNS:
            raise ValueError(f"turn must be one of {TURNS}, not {turn!r}")
        found, frontier, seen = [], [lane_id], {lane_id}
        for _ in range(max_depth):
            nxt = []
            for lid in frontier:
                for s in self.lanes[lid].successors:
                    if s in seen:
                        continue
                    seen.add(s)
                    if self.lanes[s].turn == turn and self.lanes[s].kind in DRIVING:
                        branching = len(self.lanes[lid].successors) > 1 or self.lanes[s].is_intersection
                        if turn != "straight" or branching:
                            found.append(s)
                            continue
                    nxt.append(s)
            if found:
                return found
            frontier = nxt
        return found

    def opposite_boundary(self, lane_id: str) -> np.ndarray:
        """The far kerb across the road: the outer boundary of the outermost opposite-direction lane
        (the road's own far edge when the road is one-way)."""
        toward = "left" if self.traffic == "right" else "right"
        cur = lane_id
        while self.neighbor(cur, toward):
            cur = self.neighbor(cur, toward)
        opp = self.lanes[cur].opposite
        if not opp:
            lane = self.lanes[cur]
            return (lane.left_boundary if toward == "left" else lane.right_boundary).copy()
        o = opp[0]
        away = "right" if toward == "left" else "left"
        while self.neighbor(o, away):
            o = self.neighbor(o, away)
        lane = self.lanes[o]
        return (lane.right_boundary if away == "right" else lane.left_boundary).copy()

    def route(self, start: str, goal: str, lane_change_cost: float | None = None) -> list[str]:
        """Shortest path (by length) over successors; optional lane changes at a fixed extra cost."""
        if start not in self.lanes or goal not in self.lanes:
            raise KeyError(f"unknown lane {start if start not in self.lanes else goal!r}")
        dist = {start: 0.0}
        prev: dict[str, str] = {}
        heap = [(0.0, start)]
        while heap:
            d, u = heapq.heappop(heap)
            if u == goal:
                path = [u]
                while path[-1] != start:
                    path.append(prev[path[-1]])
                return path[::-1]
            if d > dist.get(u, np.inf):
                continue
            lane = self.lanes[u]
            edges = [(v, lane.length) for v in lane.successors]
            if lane_change_cost is not None:
                edges += [(v, lane_change_cost) for v in (lane.left_neighbor, lane.right_neighbor) if v]
            for v, w in edges:
                nd = d + w
                if nd < dist.get(v, np.inf):
                    dist[v], prev[v] = nd, u
                    heapq.heappush(heap, (nd, v))
        return []

    def on_drivable(self, xy) -> np.ndarray | bool:
        """Whether point(s) lie on the drivable area (driving, bus, shoulder, parking lanes)."""
        p = np.asarray(xy, dtype=np.float64)
        res = shapely.contains_xy(self._drivable, p[..., 0], p[..., 1]) | shapely.intersects_xy(
            self._drivable.boundary, p[..., 0], p[..., 1]
        )
        return bool(res) if p.ndim == 1 else np.asarray(res)

    def lanes_touching(self, lane_id: str, kind: str) -> list[str]:
        """Ids of the lanes of `kind` whose area touches lane `lane_id`'s."""
        poly = self._polys[self._id_index[lane_id]]
        return [self.ids[j] for j in self._poly_tree.query(poly, predicate="intersects")
                if self.lanes[self.ids[j]].kind == kind and self.ids[j] != lane_id]

    def in_area(self, xy, area: str) -> np.ndarray | bool:
        """Whether point(s) lie inside a junction (area "junction": any intersection lane's area)
        or on a crosswalk (area "crosswalk")."""
        if area not in self._areas:
            pick = {"junction": lambda lo: lo.is_intersection, "crosswalk": lambda lo: lo.kind == "crosswalk"}[area]
            polys = [p for lid, p in zip(self.ids, self._polys) if pick(self.lanes[lid])]
            self._areas[area] = shapely.union_all(polys) if polys else shapely.Polygon()
            shapely.prepare(self._areas[area])
        p = np.asarray(xy, dtype=np.float64)
        res = shapely.contains_xy(self._areas[area], p[..., 0], p[..., 1])
        return bool(res) if p.ndim == 1 else np.asarray(res)

    def crosswalk_bands(self, lane_id: str) -> list[tuple[float, float]]:
        """(first, last) station of every crosswalk that crosses lane `lane_id`, in lane order
        (cached; only crosswalks whose area touches the lane's are projected)."""
        if lane_id not in self._crosswalk_bands:
            lo = self.lanes[lane_id]
            bands = []
            for xid in self.lanes_touching(lane_id, "crosswalk"):
                cl = np.asarray(self.lanes[xid].centerline, float)
                pts = np.concatenate([np.linspace(a, b, 9) for a, b in zip(cl[:-1], cl[1:])])
                s_c, d_c = min((self.frenet(lane_id, q) for q in pts), key=lambda r: abs(r[1]))
                if abs(d_c) < lo.width / 2 and 0.0 < s_c < lo.length:
                    half = self.lanes[xid].width / 2
                    bands.append((s_c - half, s_c + half))
            self._crosswalk_bands[lane_id] = sorted(bands)
        return self._crosswalk_bands[lane_id]

    def points_near(self, xy, kind: str, radius: float = 20.0, step: float = 1.0):
        """Sample points (lane id, xy, heading) on lanes of `kind` ('sidewalk', 'crosswalk', ...)
        within `radius` of xy, nearest first."""
        xy = np.asarray(xy, dtype=np.float64)
        out = []
        for j in self._poly_tree.query(shapely.Point(xy).buffer(radius)):
            lane = self.lanes[self.ids[j]]
            if lane.kind != kind:
                continue
            pts = geo.resample(lane.centerline, step=step)
            hs = geo.headings(pts)
            dd = np.linalg.norm(pts - xy, axis=1)
            for p, h, d in zip(pts, hs, dd):
                if d <= radius:
                    out.append((float(d), lane.id, p, float(h)))
        out.sort(key=lambda r: r[0])
        return [(lid, p, h) for _, lid, p, h in out]

    def bounds(self) -> tuple[float, float, float, float]:
        allp = np.concatenate([np.concatenate([l.left_boundary, l.right_boundary]) for l in self.lanes.values()])
        return (*allp.min(0), *allp.max(0))

    def summary(self) -> dict:
        kinds = {}
        for lane in self.lanes.values():
            kinds[lane.kind] = kinds.get(lane.kind, 0) + 1
        turns = {}
        for lane in self.lanes.values():
            if lane.kind in DRIVING and lane.turn != "straight":
                turns[lane.turn] = turns.get(lane.turn, 0) + 1
        return {
            "source": self.source,
            "lanes": len(self.lanes),
            "kinds": kinds,
            "turning_lanes": turns,
            "successor_edges": sum(len(l.successors) for l in self.lanes.values()),
            "neighbor_edges": sum((l.left_neighbor is not None) + (l.right_neighbor is not None) for l in self.lanes.values()),
            "opposite_edges": sum(len(l.opposite) for l in self.lanes.values()),
            "crossing_edges": sum(len(l.crossings) for l in self.lanes.values()),
        }

    def to_dict(self) -> dict:
        """The `chatdyn map export` JSON (metres, map frame)."""

        def pl(a):
            return np.round(a, 3).tolist()

        return {
            "source": self.source,
            "traffic": self.traffic,
            "frame": "map, x/y metres, heading radians CCW from +x",
            "lanes": [
                {
                    "id": l.id,
                    "kind": l.kind,
                    "centerline": pl(l.centerline),
                    "left_boundary": pl(l.left_boundary),
                    "right_boundary": pl(l.right_boundary),
                    "successors": l.successors,
                    "predecessors": l.predecessors,
                    "left_neighbor": l.left_neighbor,
                    "right_neighbor": l.right_neighbor,
                    "opposite": l.opposite,
                    "crossings": l.crossings,
                    "sidewalks": l.sidewalks,
                    "turn": l.turn,
                    "width": round(l.width, 3),
                    "length": round(l.length, 3),
                    "speed_limit": l.speed_limit,
                    "is_intersection": l.is_intersection,
                    "road": l.road,
                }
                for l in self.lanes.values()
            ],
        }


def _uniq(items) -> list:
    out = []
    for x in items:
        if x not in out:
            out.append(x)
    return out


def _link(lst: list, x):
    if x not in lst:
        lst.append(x)


def _boundary_match(points: np.ndarray, other: np.ndarray, tol: float) -> bool:
    """All sample points lie within tol of the other boundary, and directions agree."""
    if len(other) < 2:
        return False
    if float(np.dot(points[-1] - points[0], other[-1] - other[0])) <= 0:
        return False
    # Point-to-segment distances for all points at once (this runs for every candidate pair).
    a, ab = other[:-1], np.diff(other, axis=0)
    ap = points[:, None, :] - a[None]
    t = np.clip(np.einsum("psk,sk->ps", ap, ab) / np.maximum(np.einsum("sk,sk->s", ab, ab), 1e-18), 0.0, 1.0)
    d = np.linalg.norm(ap - t[..., None] * ab[None], axis=-1).min(axis=1)
    return bool(d.max() <= tol)

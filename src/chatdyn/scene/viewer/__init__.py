"""A self-contained offline browser viewer: one index.html beside scene.json.

The page inlines the scene, the map (from map.json in the same folder, when present), the script
and the style sheet, so it opens from disk with no server and no network (browsers block fetch()
on file:// pages, and a CDN would break offline use). The script (viewer.js, shipped with the
package) is a small hand-written perspective renderer on a 2-D canvas: map polygons on the ground,
vehicles as shaded boxes, pedestrians as 3-D skeletons, an orbit camera, play / pause / scrub and
follow-an-actor.

URL hash options (also what the headless-browser test uses): #t=2.5 (start paused at 2.5 s),
follow=ACTOR_ID, view=top|3d, play=1.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import orjson

from ...errors import ChatDynError

STRIPE = 0.5  # m, crosswalk stripe width and gap
_ASSETS = ("template.html", "viewer.js", "viewer.css")


def _asset(name: str) -> str:
    return resources.files(__package__).joinpath(name).read_text(encoding="utf-8")


def _flat(points, decimals: int = 2) -> list:
    return np.round(np.asarray(points, np.float64).reshape(-1, 2), decimals).reshape(-1).tolist()


def _interp(p: np.ndarray, frac: float) -> np.ndarray:
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    q = frac * s[-1]
    return np.array([np.interp(q, s, p[:, 0]), np.interp(q, s, p[:, 1])])


def _stripes(left: np.ndarray, right: np.ndarray, length: float) -> list:
    """Zebra quads across a crosswalk (between matching fractions of its two edges)."""
    n = int(length // (2 * STRIPE))
    if n < 1 or len(left) < 2 or len(right) < 2:
        return []
    start = 0.5 * (length - (2 * n - 1) * STRIPE) / length
    out = []
    for k in range(n):
        f0 = start + 2 * k * STRIPE / length
        f1 = f0 + STRIPE / length
        out.append(_flat([_interp(left, f0), _interp(left, f1), _interp(right, f1), _interp(right, f0)]))
    return out


def map_view_data(map_dict: dict) -> dict:
    """The map as the viewer draws it: lane polygons by kind, crosswalk stripes, lane edge markings."""
    lanes, stripes, marks = [], [], []
    lo, hi = np.full(2, np.inf), np.full(2, -np.inf)
    for lane in map_dict.get("lanes", []):
        try:
            left = np.asarray(lane["left_boundary"], np.float64).reshape(-1, 2)
            right = np.asarray(lane["right_boundary"], np.float64).reshape(-1, 2)
        except (KeyError, ValueError, TypeError):
            raise ChatDynError(f"map.json: lane {lane.get('id', '?')!r} lacks usable left/right boundaries") from None
        if len(left) < 2 or len(right) < 2:
            continue
        poly = np.concatenate([left, right[::-1]])
        lo, hi = np.minimum(lo, poly.min(0)), np.maximum(hi, poly.max(0))
        kind = str(lane.get("kind", "driving"))
        lanes.append({"kind": kind, "poly": _flat(poly), "junction": bool(lane.get("is_intersection", False))})
        if kind == "crosswalk":
            stripes.extend(_stripes(left, right, float(lane.get("length") or 0.0) or
                                    float(np.linalg.norm(np.diff(left, axis=0), axis=1).sum())))
        elif kind != "sidewalk" and not lane.get("is_intersection", False):
            marks.extend([_flat(left), _flat(right)])
    if not lanes:
        return {"lanes": [], "stripes": [], "marks": [], "bounds": None}
    return {"lanes": lanes, "stripes": stripes, "marks": marks,
            "bounds": np.round(np.concatenate([lo, hi]), 2).tolist()}


def scene_view_data(scene: dict) -> dict:
    """The parts of scene.json the viewer needs (body arrays flattened)."""
    actors = []
    for a in scene.get("actors", []):
        f = a.get("frames") or {}
        entry = {k: a.get(k) for k in ("id", "name", "kind", "movement", "behavior", "length", "width", "height",
                                       "executed")}
        entry["frames"] = {k: f[k] for k in ("t", "x", "y", "heading", "speed") if k in f}
        if a.get("body_pos") is not None:
            bp = np.asarray(a["body_pos"], np.float64)
            entry["bodies"] = a.get("bodies")
            entry["body_parents"] = a.get("body_parents")
            entry["body_pos"] = np.ascontiguousarray(np.round(bp.reshape(-1), 3))
            entry["n_bodies"] = int(bp.shape[1]) if bp.ndim == 3 else 0
        actors.append(entry)
    return {"instruction": scene.get("instruction", ""), "map": scene.get("map", ""), "fps": scene.get("fps", 10.0),
            "duration": scene.get("duration", 0.0), "actors": actors,
            "interactions": scene.get("interactions", []), "notes": scene.get("notes", [])}


def _script_json(obj) -> str:
    # "<" only appears inside JSON strings, so escaping it keeps "</script>" from closing the tag.
    return orjson.dumps(obj, option=orjson.OPT_SERIALIZE_NUMPY).decode().replace("<", "\\u003c")


def viewer_html(scene: dict, map_dict: dict | None = None) -> str:
    """The whole page as one string (scene.json and map.json objects in, HTML out)."""
    template, script, style = (_asset(n) for n in _ASSETS)
    data = {"scene": scene_view_data(scene), "map": map_view_data(map_dict or {})}
    title = str(scene.get("instruction", "scene"))[:120]
    title = title.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
    # Plain replacement (not str.format): the script and style are full of braces.
    return (template.replace("/*@STYLE@*/", style).replace("/*@SCRIPT@*/", script)
            .replace("@TITLE@", title).replace("/*@DATA@*/", _script_json(data)))


def write_viewer(scene_dir: str | Path, out: str | Path | None = None) -> Path:
    """Write index.html next to scene.json in scene_dir (map.json there is drawn when present)."""
    scene_dir = Path(scene_dir)
    scene_path = scene_dir / "scene.json" if scene_dir.is_dir() else scene_dir
    if not scene_path.exists():
        raise ChatDynError(f"{scene_dir}: no scene.json (write one with `chatdyn generate ... --out DIR`)")
    try:
        scene = orjson.loads(scene_path.read_bytes())
    except orjson.JSONDecodeError as e:
        raise ChatDynError(f"{scene_path}: not valid JSON ({e})") from e
    if not isinstance(scene, dict) or not isinstance(scene.get("actors"), list):
        raise ChatDynError(f"{scene_path}: not a scene file (no 'actors' list)")
    map_path = scene_path.parent / "map.json"
    map_dict = None
    if map_path.exists():
        try:
            map_dict = orjson.loads(map_path.read_bytes())
        except orjson.JSONDecodeError as e:
            raise ChatDynError(f"{map_path}: not valid JSON ({e})") from e
    out = Path(out) if out is not None else scene_path.parent / "index.html"
    out.write_text(viewer_html(scene, map_dict), encoding="utf-8")
    return out

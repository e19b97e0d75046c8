"""Execute planned scenes: every vehicle of every plan in ONE batched rollout, every pedestrian in
batched MJX rollouts, then a consistency check of the executed scene.

    >>> from chatdyn.scene.execute import execute_plans
    >>> scenes = execute_plans(plans)        # plans: list[ScenePlan] from chatdyn.plan.planner

Vehicles: `chatdyn.vehicle.executor.track_plans` on vehicle-only copies of all plans (one jit call;
it pads vehicles and frames to a few fixed shapes so compiles are reused across calls). Frames at
the plan's 10 Hz, frame k at t = k * 0.1 s.

Pedestrians: `chatdyn.pedestrian.executor.track_pedestrians` on pedestrian-only copies, laid out by
`pedestrian_layout` (below); it stacks plans in order and actors in order, so its batch rows are our
slots, and pads the batch to a power of two >= 4 and frames to a multiple of 64. Executed pedestrians have 30 Hz frames,
frame j at t = j / 30 s, on the same clock as the vehicles (t = 0 is the plan's first frame), so
vehicle frame k and pedestrian frame 3k are the same instant. When no trained pedestrian policy is
shipped (or the executor is absent), pedestrians keep their planned 10 Hz trajectory, are written
with "executed": false, and the scene's notes say so with the reason.

Pedestrian batch layout (so interacting pairs can later be simulated together in one model):
pedestrians of one plan that interact (an interaction such as push / pat / arm around the shoulder,
or a dependency on another pedestrian's trajectory, e.g. following) form one *interaction group*;
a lone pedestrian is a group of one. Groups take consecutive rows of the batch, in plan order and
then in the order of their first member in the plan; each pedestrian records
`extra["batch"] = {"row", "group", "member", "group_size"}` and the scene records
`extra["pedestrian_groups"]` (lists of actor ids). The executor's padding rows come last.

Behaviours ("waving") and interactions are carried as labels from the plan; the current single-skill
policy does not perform them, and the scene's notes and `extra["labels"]` say so.

After execution the actors are checked against each other on the common 10 Hz clock with the
planner's collision test (chatdyn.plan.collisions): overlaps that the executed tracks introduce,
beyond what the plan already reported, become notes and `extra["executed_collisions"]`.
"""

from __future__ import annotations

import contextlib
import copy
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import ChatDynError
from ..plan import collisions
from ..schema import ActorPlan, ScenePlan, Trajectory

VEHICLE_HZ = 10.0
PEDESTRIAN_HZ = 30.0
CONTACT_MARGIN = 0.0  # m: executed tracks are tested for real contact, not the planner's safety margin
# scene notes that say the same for a whole batch (`chatdyn generate` prints them once, not per scene)
LABELS_NOTE = "behaviours and interactions are labels from the plan, not physically executed: "
NOT_SIMULATED_NOTE = "were NOT physically simulated"
# the executor re-simulated these falls (executor.RETRIES) and every try fell: the frames show the fall
FELL_NOTE = ("fell in every simulation the pedestrian executor ran (the first and its retries); their frames show "
             "the fall, and extra[\"executor\"][\"fell\"] is true")


def is_batch_note(note: str) -> bool:
    return note.startswith(LABELS_NOTE) or NOT_SIMULATED_NOTE in note

Progress = Callable[[str, int, int], None]  # (stage, done, total)


# ------------------------------------------------------------------------------- batch layout

@dataclass(frozen=True)
class PedestrianSlot:
    """One row of the pedestrian batch."""

    row: int
    plan_index: int
    actor_id: str
    group: int  # global group index; a group's members occupy consecutive rows
    member: int  # position inside the group
    group_size: int


def interaction_groups(plan: ScenePlan) -> list[list[str]]:
    """Pedestrian ids of one plan grouped by interaction (union of interactions and pedestrian-on-
    pedestrian trajectory dependencies); groups ordered by their first member's place in the plan."""
    peds = [a.id for a in plan.actors if a.kind == "pedestrian"]
    parent = {p: p for p in peds}

    def root(p):
        while parent[p] != p:
            parent[p] = parent[parent[p]]
            p = parent[p]
        return p

    def join(a, b):
        if a in parent and b in parent and a != b:
            ra, rb = root(a), root(b)
            if ra != rb:
                first, second = sorted((ra, rb), key=peds.index)
                parent[second] = first

    for it in plan.interactions:
        members = [m for m in (it.get("actors") or []) if m in parent] if isinstance(it, dict) else []
        for m in members[1:]:
            join(members[0], m)
    for a in plan.actors:
        dep = a.depend[0] if a.depend else None
        if a.kind == "pedestrian" and dep in parent and (len(a.depend) < 2 or a.depend[1] == "trajectory"):
            join(a.id, dep)
    groups: dict[str, list[str]] = {}
    for p in peds:
        groups.setdefault(root(p), []).append(p)
    return sorted(groups.values(), key=lambda g: peds.index(g[0]))


def pedestrian_layout(plans: list[ScenePlan]) -> list[PedestrianSlot]:
    """The rows of the pedestrian batch (without padding): interaction groups kept adjacent."""
    slots, group = [], 0
    for pi, plan in enumerate(plans):
        for members in interaction_groups(plan):
            for m, aid in enumerate(members):
                slots.append(PedestrianSlot(len(slots), pi, aid, group, m, len(members)))
            group += 1
    return slots


# ------------------------------------------------------------------------------------ helpers

def device_context(device):
    """A context that makes `device` JAX's default: None (JAX's choice), 'cpu', 'gpu'/'cuda', or a jax.Device."""
    if device is None:
        return contextlib.nullcontext()
    import jax

    if isinstance(device, str):
        name = {"cuda": "gpu"}.get(device.lower(), device.lower())
        try:
            devs = jax.devices(name)
        except RuntimeError as e:
            raise ChatDynError(f"device {device!r} is not available here ({e}); use 'cpu' or leave device unset") \
                from None
        device = devs[0]
    if device == jax.devices()[0] and jax.config.jax_default_device is None:
        # Already the default: a default_device context would only add a second compile cache entry.
        return contextlib.nullcontext()
    return jax.default_device(device)


def _sub_plan(plan: ScenePlan, actors: list[ActorPlan], interactions: list[dict]) -> ScenePlan:
    return ScenePlan(instruction=plan.instruction, map=plan.map, dt=plan.dt, actors=actors,
                     interactions=interactions, schedule=plan.schedule, notes=[], seed=plan.seed, extra={})


def _vehicle_args(vehicle_params):
    """track_plans keyword arguments from vehicle_params: None (shipped TD3), (params, meta), or a
    classical controller name ('pure_pursuit', 'stanley', 'lqr', 'mpc', 'ilqr')."""
    if vehicle_params is None:
        return {}
    if isinstance(vehicle_params, str):
        return {"controller": vehicle_params}
    if isinstance(vehicle_params, tuple) and len(vehicle_params) == 2:
        return {"params": vehicle_params[0], "meta": vehicle_params[1]}
    raise ChatDynError("vehicle_params must be None, a (params, meta) pair from chatdyn.vehicle.executor.load_policy, "
                       f"or a controller name, not {type(vehicle_params).__name__}")


def _track_vehicles(plans: list[ScenePlan], vehicle_params) -> tuple[list[ScenePlan | None], dict[int, str]]:
    """Vehicle-only plans tracked in one batched call; when the batch is refused (a PlanError for one
    plan), each plan is tracked alone so only the bad ones fail. Returns (tracked or None, errors)."""
    from ..vehicle.executor import track_plans

    kwargs = _vehicle_args(vehicle_params)
    subs = [_sub_plan(p, [a for a in p.actors if a.kind == "vehicle"], []) for p in plans]
    todo = [i for i, s in enumerate(subs) if s.actors]
    out: list[ScenePlan | None] = list(subs)
    if not todo:
        return out, {}
    try:
        for i, t in zip(todo, track_plans([subs[i] for i in todo], **kwargs)):
            out[i] = t
        return out, {}
    except ChatDynError:
        pass
    errors = {}
    for i in todo:
        try:
            out[i] = track_plans([subs[i]], **kwargs)[0]
        except ChatDynError as e:
            out[i], errors[i] = None, f"vehicle executor: {e}"
    return out, errors


def _track_pedestrians(plans: list[ScenePlan], slots: list[PedestrianSlot], pedestrian_params, key,
                       timings: dict | None = None):
    """(per plan: {actor id: executed ActorPlan}, notes per plan, reason when not executed or None)."""
    try:
        from ..pedestrian.executor import track_pedestrians
    except ImportError:  # the layer, or its entry point, is not in this version
        return None, {}, "this version has no pedestrian executor (chatdyn.pedestrian.executor.track_pedestrians)"
    by_plan: dict[int, list[PedestrianSlot]] = {}
    for s in slots:
        by_plan.setdefault(s.plan_index, []).append(s)
    order = sorted(by_plan)
    subs = []
    for pi in order:
        plan = plans[pi]
        ids = [s.actor_id for s in by_plan[pi]]
        actors = [copy.deepcopy(plan.actor(i)) for i in ids]
        inter = [it for it in plan.interactions if isinstance(it, dict) and set(it.get("actors") or []) <= set(ids)]
        subs.append(_sub_plan(plan, actors, inter))
    try:  # track_pedestrians stacks plans in order, actors in order: its rows are our slots
        done = track_pedestrians(subs, params=pedestrian_params, key=key, timings=timings)
    except ChatDynError as e:
        return None, {}, str(e)
    executed, notes = {}, {}
    for pi, sub in zip(order, done):
        executed[pi] = {a.id: a for a in sub.actors}
        notes[pi] = list(sub.notes)
    return executed, notes, None


def _at(frames, t: np.ndarray) -> Trajectory:
    """An actor's frames (a dict of arrays, or a Trajectory) sampled at times t (linear; heading unwrapped)."""
    if isinstance(frames, Trajectory):
        frames = {k: getattr(frames, k) for k in ("t", "x", "y", "heading", "speed")}
    ft = np.asarray(frames["t"], np.float64)
    h = np.unwrap(np.asarray(frames["heading"], np.float64))
    return Trajectory(t=t, x=np.interp(t, ft, frames["x"]), y=np.interp(t, ft, frames["y"]),
                      heading=np.interp(t, ft, h), speed=np.interp(t, ft, frames["speed"]))


def executed_collisions(scene: ScenePlan) -> list[dict]:
    """Pairs whose executed tracks touch (on the plan's 10 Hz clock) although their planned tracks do
    not; interacting pairs (meant to touch) are exempt."""
    exempt = {frozenset(it.get("actors") or []) for it in scene.interactions if isinstance(it, dict)}
    movers = [a for a in scene.actors if len(a.trajectory) > 1]
    if len(movers) < 2:
        return []
    t = max((a.trajectory.t for a in movers), key=len)

    def body(a: ActorPlan, traj: Trajectory) -> collisions.Body:
        return collisions.Body(a.id, a.kind, a.length, a.width, traj)

    planned = {frozenset((c.a, c.b)) for c in collisions.detect([body(a, _at(a.trajectory, t)) for a in movers],
                                                                exempt, CONTACT_MARGIN)}
    run = [body(a, _at(a.frames, t) if a.frames is not None else _at(a.trajectory, t)) for a in movers]
    return [c.to_dict() for c in collisions.detect(run, exempt, CONTACT_MARGIN) if frozenset((c.a, c.b)) not in planned]


def _labels(scene: ScenePlan) -> dict:
    behaviors = {a.id: a.behavior for a in scene.actors if a.behavior}
    return {"behaviors": behaviors, "interactions": [dict(it) for it in scene.interactions],
            "physically_executed": False,
            "why": "the shipped pedestrian policy walks planned paths; behaviours and interactions are labels "
                   "until the multi-task pedestrian policy exists"}


# --------------------------------------------------------------------------------- public API

@dataclass
class ExecuteReport:
    """What execute_plans did, beside the scenes: stage seconds and per-plan failures."""

    seconds: dict
    errors: dict  # plan index -> one-line reason (that plan could not be executed)
    pedestrians_executed: bool
    pedestrian_reason: str | None
    pedestrian_slots: list


def execute_plans(plans: list[ScenePlan], *, device=None, vehicle_params=None, pedestrian_params=None, key=None,
                  progress: Progress | None = None, report: dict | None = None) -> list[ScenePlan]:
    """Execute all plans; returns new ScenePlans in order (inputs untouched) with vehicles' and, when a
    pedestrian policy is shipped, pedestrians' frames. A plan the vehicle executor refuses comes back
    unchanged with a note, and `report["errors"]` (when a dict is passed) names it.

    device: None, 'cpu', 'gpu' or a jax.Device. vehicle_params: None (shipped TD3), (params, meta), or a
    classical controller name. pedestrian_params / key: passed to track_pedestrians (key defaults to
    PRNGKey(first plan's seed)). progress(stage, done, total) is called as 'vehicles' and 'pedestrians'
    finish; `report` is filled with an ExecuteReport under "execute"."""
    if isinstance(plans, ScenePlan):
        raise ChatDynError("execute_plans takes a list of ScenePlans (wrap one plan in a list)")
    plans = list(plans)
    for i, p in enumerate(plans):
        if not isinstance(p, ScenePlan):
            raise ChatDynError(f"execute_plans: item {i} is a {type(p).__name__}, not a ScenePlan "
                               "(drop PlanFailure entries first)")
    out = [copy.deepcopy(p) for p in plans]
    seconds = {"vehicles": 0.0, "pedestrians": 0.0, "check": 0.0}
    progress = progress or (lambda *_: None)
    with device_context(device):
        t0 = time.perf_counter()
        tracked, errors = _track_vehicles(out, vehicle_params)
        for pi, sub in enumerate(tracked):
            if sub is None:
                out[pi].notes.append(f"not executed: {errors[pi]}")
                continue
            for a in sub.actors:
                dst = out[pi].actor(a.id)
                dst.frames, dst.extra = a.frames, a.extra
        seconds["vehicles"] = time.perf_counter() - t0
        progress("vehicles", 1, 1)

        t0 = time.perf_counter()
        live = [p if i not in errors else _sub_plan(p, [], []) for i, p in enumerate(out)]
        slots = pedestrian_layout(live)
        reason = None
        executed = {}
        if slots:
            if key is None:
                import jax

                key = jax.random.PRNGKey(int(out[0].seed))
            ped_times: dict = {}
            executed, ped_notes, reason = _track_pedestrians(live, slots, pedestrian_params, key, ped_times)
            if "rollout" in ped_times:  # the physics + policy part of the pedestrian seconds
                seconds["pedestrian_rollout"] = ped_times["rollout"]
            executed = executed or {}
            for pi, notes in ped_notes.items():
                out[pi].notes.extend(n for n in notes if n not in out[pi].notes)
        seconds["pedestrians"] = time.perf_counter() - t0
        progress("pedestrians", 1, 1)

    t0 = time.perf_counter()
    reason = reason or "the pedestrian executor returned no frames"
    slots_of: dict[int, list[PedestrianSlot]] = {}
    for s in slots:
        slots_of.setdefault(s.plan_index, []).append(s)
    for pi, scene in enumerate(out):
        mine = slots_of.get(pi, [])
        for s in mine:
            actor = scene.actor(s.actor_id)
            done = executed.get(pi, {}).get(s.actor_id)
            if done is not None and done.frames is not None:
                actor.frames = done.frames
                actor.extra = {**actor.extra, **done.extra}
            else:
                actor.frames = None  # written as the planned trajectory with "executed": false
                actor.extra = {**actor.extra, "executor": {"kind": "pedestrian", "executed": False, "reason": reason}}
            actor.extra["batch"] = {"row": s.row, "group": s.group, "member": s.member, "group_size": s.group_size}
        if mine:
            scene.extra["pedestrian_groups"] = interaction_groups(live[pi])
            not_run = [s.actor_id for s in mine if scene.actor(s.actor_id).frames is None]
            if not_run:
                scene.notes.append(f"pedestrians {', '.join(not_run)} {NOT_SIMULATED_NOTE} ({reason}); their "
                                   f"frames are the planned {VEHICLE_HZ:g} Hz path, marked \"executed\": false")
            fallen = [s.actor_id for s in mine if scene.actor(s.actor_id).extra.get("executor", {}).get("fell")]
            if fallen:
                scene.notes.append(f"pedestrians {', '.join(fallen)} {FELL_NOTE}")
        labels = _labels(scene)
        if labels["behaviors"] or labels["interactions"]:
            scene.extra["labels"] = labels
            parts = [f"{k}: {v}" for k, v in labels["behaviors"].items()]
            parts += [f"{it.get('type')} ({', '.join(map(str, it.get('actors') or []))})"
                      for it in labels["interactions"]]
            scene.notes.append(LABELS_NOTE + "; ".join(parts))
        scene.extra["timebase"] = _timebase(scene)
        if pi not in errors:
            hits = executed_collisions(scene)
            if hits:
                scene.extra["executed_collisions"] = hits
                for h in hits:
                    a, b = h["actors"]
                    scene.notes.append(f"executed {a} and {b} touch from t={h['t_first']:.1f}s to {h['t_last']:.1f}s "
                                       "(tracking error; their plans keep apart)")
    seconds["check"] = time.perf_counter() - t0
    if report is not None:
        ran = bool(slots) and all(out[s.plan_index].actor(s.actor_id).frames is not None for s in slots)
        report["execute"] = ExecuteReport(seconds, errors, ran, None if ran or not slots else reason, slots)
    return out


def _timebase(scene: ScenePlan) -> dict:
    """How the actors' frames share one clock (recorded in the scene so readers need not guess)."""
    rates = {}
    for a in scene.actors:
        t = a.frames["t"] if a.frames is not None else a.trajectory.t
        if len(t) > 1:
            rates[a.id] = round(1.0 / float(np.median(np.diff(np.asarray(t, np.float64)))), 3)
    return {"clock": "seconds from the scene start, one clock for every actor (t = 0 is the plan's first frame)",
            "vehicle_hz": VEHICLE_HZ, "pedestrian_hz_executed": PEDESTRIAN_HZ, "actor_hz": rates,
            "align": "vehicle frame k and executed-pedestrian frame 3k are the same instant"}

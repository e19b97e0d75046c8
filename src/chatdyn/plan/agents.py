"""Oracle and actor agents: prompts, answer validation, the planning schedule, dependency exchange.

The oracle reads the instruction and answers agents, guides, interactions and a schedule (stages).
Actors are asked stage by stage; the actors of one stage are asked concurrently. Before an actor's
keypoints are resolved (by `realise`, given by the planner), it receives the plan of every agent
planned before it — the start, end or trajectory it asked for in `depend`.

The same code drives a real LLM (`LLMClient`) and the offline planner (`OfflineLLM`): both answer
`complete_json(messages, schema, validate, name)` and are validated by the same schemas and checks.
"""

from __future__ import annotations

import asyncio
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import orjson

from ..errors import PlanError

VEHICLE_MOVEMENTS = ("static", "straight", "turn_left", "turn_right", "u_turn", "lane_change_left",
                     "lane_change_right", "lane_change", "overtake", "pull_over", "follow", "yield", "stop")
# "either": whichever same-direction lane the road has beside the vehicle (left first)
LANE_SIDES = ("left", "right", "either")
PEDESTRIAN_MOVEMENTS = ("static", "walk_sidewalk", "cross_road", "follow")
# start relations that name a place rather than another agent (start.of is null)
PLACE_RELATIONS = ("at_junction", "at_crosswalk")
VEHICLE_CATEGORIES = ("car", "taxi", "truck", "bus", "van", "motorcycle", "bicycle")
PEDESTRIAN_CATEGORIES = ("adult", "child")
DEPEND_KINDS = ("start", "end", "trajectory", "none")


def prompts_dir() -> Path:
    """$CHATDYN_PROMPTS, else prompts/ at the project root."""
    env = os.environ.get("CHATDYN_PROMPTS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "prompts"


@lru_cache(maxsize=None)
def _read(name: str) -> str:
    path = prompts_dir() / name
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise PlanError(f"prompt file {path} is missing (set CHATDYN_PROMPTS to the prompts/ folder)") from None


@lru_cache(maxsize=None)
def load_json(name: str) -> Any:
    try:
        return orjson.loads(_read(name))
    except orjson.JSONDecodeError as e:
        raise PlanError(f"prompt file {prompts_dir() / name} is not valid JSON ({e})") from None


def oracle_schema() -> dict:
    return load_json("oracle.schema.json")


def actor_schema() -> dict:
    return load_json("actor.schema.json")


def template(name: str) -> tuple[str, str]:
    """(system, user) parts of a prompt template ('## system' / '## user' sections)."""
    text = _read(name)
    if "## system" not in text or "## user" not in text:
        raise PlanError(f"prompt template {name} needs '## system' and '## user' sections")
    system = text.split("## system", 1)[1].split("## user", 1)[0].strip()
    user = text.split("## user", 1)[1].strip()
    return system, user


def render(text: str, **values: str) -> str:
    for k, v in values.items():
        text = text.replace("{{" + k + "}}", v)
    return text


def _json(obj) -> str:
    return orjson.dumps(obj).decode()


def vocabulary_text() -> str:
    v = load_json("vocabulary.json")
    lines = ["vehicles: " + "; ".join(f"{k} ({d})" for k, d in v["vehicle_movements"].items()),
             "pedestrians: " + "; ".join(f"{k} ({d})" for k, d in v["pedestrian_movements"].items()),
             "interactions (pedestrian pairs): " + "; ".join(f"{k} ({d})" for k, d in v["interaction_types"].items()),
             "pedestrian behaviours are free text, e.g. " + ", ".join(v["behavior_examples"])]
    return "\n".join(lines)


def oracle_messages(instruction: str, map_summary: str) -> list[dict]:
    system, user = template("oracle.md")
    system = render(system, vocabulary=vocabulary_text(), map=map_summary, schema=_json(oracle_schema()))
    msgs = [{"role": "system", "content": system}]
    for ex in load_json("oracle.examples.json"):
        msgs.append({"role": "user", "content": render(user, instruction=ex["instruction"])})
        msgs.append({"role": "assistant", "content": _json(ex["answer"])})
    msgs.append({"role": "user", "content": render(user, instruction=instruction.strip())})
    return msgs


def agent_record(agent: dict) -> dict:
    return {k: agent[k] for k in ("id", "type", "category", "movement", "speed", "start")}


def actor_messages(agent: dict, planned: dict[str, dict], map_summary: str) -> list[dict]:
    system, user = template("actor.md")
    describe = f"{agent['id']} ({agent['type']}, {agent['category']}, {agent['movement']}, {agent['speed']} m/s)"
    planned_ids = ", ".join(planned) or "nobody (depend on no one)"
    system = render(system, agent=describe, planned=planned_ids, map=map_summary,
                    context=_json(planned) if planned else "none", schema=_json(actor_schema()))
    msgs = [{"role": "system", "content": system}]
    for ex in load_json("actor.examples.json"):
        msgs.append({"role": "user", "content": f"Your record: {ex['agent']}\n" + render(user, guide=ex["guide"])})
        msgs.append({"role": "assistant", "content": _json(ex["answer"])})
    msgs.append({"role": "user", "content": f"Your record: {_json(agent_record(agent))}\n"
                                            f"Planned before you: {_json(planned)}\n" + render(user, guide=agent["guide"])})
    return msgs


# ------------------------------------------------------------------------------------ validation

def validate_oracle(answer: dict) -> None:
    """Checks beyond the schema; raises ValueError naming the problem (the LLM is re-asked with it)."""
    agents = answer["agents"]
    ids = [a["id"] for a in agents]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise ValueError(f"agent ids must be unique; repeated: {', '.join(dup)}")
    by_id = {a["id"]: a for a in agents}
    for a in agents:
        allowed = VEHICLE_MOVEMENTS if a["type"] == "vehicle" else PEDESTRIAN_MOVEMENTS
        if a["movement"] not in allowed:
            raise ValueError(f"agent {a['id']} is a {a['type']}; its movement must be one of {', '.join(allowed)}, "
                             f"not {a['movement']}")
        cats = VEHICLE_CATEGORIES if a["type"] == "vehicle" else PEDESTRIAN_CATEGORIES
        if a["category"] not in cats:
            raise ValueError(f"agent {a['id']} is a {a['type']}; its category must be one of {', '.join(cats)}")
        st = a["start"]
        if st["of"] is not None:
            if st["of"] not in by_id or st["of"] == a["id"]:
                raise ValueError(f"agent {a['id']}: start.of must name another agent, not {st['of']!r}")
        elif st["relation"] not in ("none", "oncoming", "crossing", *PLACE_RELATIONS):
            raise ValueError(f"agent {a['id']}: start relation {st['relation']} needs start.of (the other agent)")
    for it in answer["interactions"]:
        x, y = it["actors"]
        for z in (x, y):
            if z not in by_id:
                raise ValueError(f"interaction {it['type']} names unknown agent {z!r}")
            if by_id[z]["type"] != "pedestrian":
                raise ValueError(f"interaction {it['type']} is between pedestrians; {z} is a {by_id[z]['type']}")
        if x == y:
            raise ValueError(f"interaction {it['type']} needs two different agents")
    stage_of: dict[str, int] = {}
    for k, stage in enumerate(answer["schedule"]):
        for aid in stage:
            if aid not in by_id:
                raise ValueError(f"schedule names unknown agent {aid!r}")
            if aid in stage_of:
                raise ValueError(f"schedule lists {aid} twice")
            stage_of[aid] = k
    missing = [i for i in ids if i not in stage_of]
    if missing:
        raise ValueError(f"schedule leaves out {', '.join(missing)}")
    for a in agents:
        of = a["start"]["of"]
        if of is not None and stage_of[of] >= stage_of[a["id"]]:
            raise ValueError(f"schedule: {a['id']} starts relative to {of}, so it must come in a later stage")
    for it in answer["interactions"]:
        x, y = it["actors"]
        if stage_of[y] >= stage_of[x]:
            raise ValueError(f"schedule: {x} acts on {y} ({it['type']}), so {x} must come in a later stage than {y}")


def make_actor_validator(agent: dict, planned: dict[str, dict]) -> Callable[[dict], None]:
    def validate(ans: dict) -> None:
        dep_id, dep_kind = ans["depend"]
        if dep_kind not in DEPEND_KINDS:
            raise ValueError(f"depend[1] must be one of {', '.join(DEPEND_KINDS)}, not {dep_kind!r}")
        if (dep_id is None) != (dep_kind == "none"):
            raise ValueError("depend must be [null, \"none\"] or [agent_id, start|end|trajectory]")
        if dep_id is not None and dep_id not in planned:
            raise ValueError(f"depend names {dep_id!r}, but you may depend only on agents planned before you: "
                             f"{', '.join(planned) or 'none'}")
        kps = ans["keypoints"]
        if agent["movement"] != "static" and not kps:
            raise ValueError(f"{agent['id']} moves ({agent['movement']}), so it needs at least one keypoint")
        for i, kp in enumerate(kps):
            t = kp["type"]
            need = {0: ("position", "line", "direction"), 1: ("relation",), 2: ("point",)}[int(t)]
            miss = [f for f in need if f not in kp]
            if miss:
                raise ValueError(f"keypoints[{i}] (type {t}) needs {', '.join(miss)}")
            if t == 1 and kp["relation"] == "same_direction_adjacent" and kp.get("side") not in LANE_SIDES:
                raise ValueError(f"keypoints[{i}]: same_direction_adjacent needs side (left, right or either), "
                                 f"got {kp.get('side')!r}")
            if t == 2:
                if dep_id is None:
                    raise ValueError(f"keypoints[{i}] is agent-based (type 2), so depend must name that agent")
                if kp["point"] == "trajectory" and (len(kps) != 1 or dep_kind != "trajectory"):
                    raise ValueError(f"keypoints[{i}]: a trajectory keypoint must be the only keypoint, with "
                                     f"depend [{dep_id}, \"trajectory\"]")
    return validate


# ---------------------------------------------------------------------------------- orchestration

@dataclass
class AgentRun:
    oracle: dict
    answers: dict[str, dict] = field(default_factory=dict)
    plans: dict[str, Any] = field(default_factory=dict)  # id -> whatever `realise` returns
    notes: list[str] = field(default_factory=list)


async def ask_oracle(llm, instruction: str, map_summary: str) -> dict:
    return await llm.complete_json(oracle_messages(instruction, map_summary), oracle_schema(), validate_oracle,
                                   name="oracle")


async def ask_actor(llm, agent: dict, planned: dict[str, dict], map_summary: str) -> dict:
    return await llm.complete_json(actor_messages(agent, planned, map_summary), actor_schema(),
                                   make_actor_validator(agent, planned), name=f"actor:{agent['id']}")


Realise = Callable[[dict, dict], Any]
Summarise = Callable[[dict, Any], dict]


async def run_agents(llm, instruction: str, map_summary: str,
                     begin: Callable[[dict], tuple[Realise, Summarise]]) -> AgentRun:
    """Oracle, then actors stage by stage (concurrently within a stage). `begin(oracle)` returns
    `realise(agent, answer) -> plan`, called as each actor's answer is in, after the plans of the
    agents it may depend on exist, and `summarise(agent, plan) -> dict`, what later actors are told
    about that plan (its start, end and movement)."""
    oracle = await ask_oracle(llm, instruction, map_summary)
    realise, summarise = begin(oracle)
    run = AgentRun(oracle)
    by_id = {a["id"]: a for a in oracle["agents"]}
    planned_ctx: dict[str, dict] = {}
    for stage in oracle["schedule"]:
        snapshot = dict(planned_ctx)
        answers = await asyncio.gather(*(ask_actor(llm, by_id[aid], snapshot, map_summary) for aid in stage))
        for aid, ans in zip(stage, answers):
            run.answers[aid] = ans
            run.plans[aid] = realise(by_id[aid], ans)
            planned_ctx[aid] = summarise(by_id[aid], run.plans[aid])
    return run

"""`FIELD=VALUE` overrides of frozen config dataclasses, for the training scripts' command lines.

FIELD may be dotted into nested configs (`env.max_deviation=3`, `env.limits.max_lat_accel=0`); VALUE
is parsed as the type of the field's current value (bool, int, float, str; a tuple as comma-separated
items of its current items' type, floats when empty). A wrong name or value
raises ValueError naming it and the fields that exist.
"""

from __future__ import annotations

import dataclasses

_BOOLS = {"true": True, "1": True, "false": False, "0": False}


def _parse(name: str, raw: str, current):
    kind = type(current)
    try:
        if kind is bool:
            return _BOOLS[raw.lower()]
        if kind in (int, float, str):
            return kind(raw)
        if kind is tuple:  # items typed as the current tuple's (float when it is empty)
            item = type(current[0]) if current else float
            return tuple(item(x) for x in raw.split(",") if x.strip())
    except (KeyError, ValueError):
        raise ValueError(f"{name}={raw!r} is not a valid {kind.__name__}") from None
    raise ValueError(f"{name} is a {kind.__name__}: only bool, int, float, str and tuple fields can be set here")


def _set(cfg, path: list[str], raw: str, full: str):
    fields = {f.name for f in dataclasses.fields(cfg)}
    head = path[0]
    if head not in fields:
        raise ValueError(f"{full!r}: {type(cfg).__name__} has no field {head!r} (fields: {', '.join(sorted(fields))})")
    current = getattr(cfg, head)
    if len(path) > 1:
        if not dataclasses.is_dataclass(current):
            raise ValueError(f"{full!r}: {head} is not a nested config")
        return dataclasses.replace(cfg, **{head: _set(current, path[1:], raw, full)})
    if dataclasses.is_dataclass(current):
        raise ValueError(f"{full!r}: {head} is a nested config; name one of its fields ({head}.FIELD=VALUE)")
    return dataclasses.replace(cfg, **{head: _parse(full.partition("=")[0], raw, current)})


def apply_overrides(cfg, items: list[str]):
    """`cfg` with each FIELD=VALUE of `items` applied in order."""
    for item in items:
        name, sep, raw = item.partition("=")
        if not sep or not name:
            raise ValueError(f"{item!r} is not FIELD=VALUE")
        cfg = _set(cfg, name.split("."), raw, item)
    return cfg


__all__ = ["apply_overrides"]

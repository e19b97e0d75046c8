"""Pairwise collision detection over time and resolution by re-timing."""

from __future__ import annotations

import numpy as np

from chatdyn.plan import collisions as col
from chatdyn.schema import Trajectory

T = np.arange(0, 12.01, 0.1)


def _line(x0, y0, h, v, t=T):
    return Trajectory(t=t, x=x0 + np.cos(h) * v * t, y=y0 + np.sin(h) * v * t, heading=np.full(len(t), h),
                      speed=np.full(len(t), v))


def _car(name, traj, movable=True):
    return col.Body(name, "vehicle", 4.5, 1.8, traj, movable)


def test_box_overlap_respects_orientation():
    a = _car("a", _line(0, 0, 0.0, 0.0))
    # side by side 2.2 m apart: clear; rotated 90 degrees at 2.2 m ahead: overlapping the long side
    assert not col.overlap(a, _car("b", _line(0, 2.2, 0.0, 0.0)), margin=0.0).any()
    assert col.overlap(a, _car("b", _line(2.2, 0, np.pi / 2, 0.0)), margin=0.0).all()
    assert not col.overlap(a, _car("b", _line(4.6, 0, 0.0, 0.0)), margin=0.0).any()
    ped = col.Body("p", "pedestrian", 0.5, 0.5, _line(0, 1.1, 0.0, 0.0))
    assert col.overlap(a, ped, margin=0.0).all()  # 1.1 m from the centre: inside 0.9 + 0.3
    ped2 = col.Body("p", "pedestrian", 0.5, 0.5, _line(2.7, 0.0, 0.0, 0.0))
    assert not col.overlap(a, ped2, margin=0.0).any()


def test_detect_reports_time_span_and_skips_exempt_pairs():
    a = _car("a", _line(-30, 0, 0.0, 5.0))
    b = _car("b", _line(0, -30, np.pi / 2, 5.0))  # both reach the origin at t = 6 s
    cols = col.detect([a, b])
    assert len(cols) == 1 and 5.0 < cols[0].t_first < 6.0 < cols[0].t_last < 7.0
    assert col.detect([a, b], exempt={frozenset(("a", "b"))}) == []


def test_slow_blend_keeps_the_path_and_never_reverses():
    tr = _line(0, 0, 0.3, 8.0)
    slow = col.slow_blend(tr, t_on=3.0, t_off=6.0, beta=0.0, ramp=1.5)
    assert np.all(np.diff(np.hypot(slow.x - tr.x[0], slow.y - tr.y[0])) >= -1e-9)
    # points stay on the original line
    d = np.abs(-(slow.x - tr.x[0]) * np.sin(0.3) + (slow.y - tr.y[0]) * np.cos(0.3))
    assert d.max() < 1e-6
    assert slow.speed[int(4.5 / 0.1)] < 0.2 and slow.speed[5] > 7.5 and slow.speed[-1] > 7.5


def test_resolve_retimes_the_lower_priority_actor():
    a = _car("a", _line(-30, 0, 0.0, 5.0))
    b = _car("b", _line(0, -30, np.pi / 2, 5.0))
    bodies, log, unresolved = col.resolve([a, b], priority={"a": 0, "b": 1})
    assert unresolved == [] and log and log[0]["actor"] == "b"
    new_b = next(x for x in bodies if x.id == "b")
    np.testing.assert_allclose(next(x for x in bodies if x.id == "a").traj.x, a.traj.x)
    assert col.detect(bodies) == []
    assert new_b.traj.y[-1] > 0.0  # it still gets through after waiting


def test_what_cannot_be_resolved_is_reported():
    parked = _car("p", _line(0, 0, 0.0, 0.0), movable=False)
    stuck = _car("s", _line(1.0, 0.5, 0.0, 0.0), movable=False)  # overlapping from the start, neither moves
    bodies, log, unresolved = col.resolve([parked, stuck], priority={})
    assert len(unresolved) == 1 and {unresolved[0].a, unresolved[0].b} == {"p", "s"} and log == []


def test_retime_prefers_waiting_where_wait_ok_allows():
    # a car heading east meets a slow crossing at x = 20 and must stop for it; it may not stand still
    # beyond x = 8 (as a car may not wait inside the junction it yields in)
    me = _car("me", _line(0.0, 0.0, 0.0, 5.0))
    other = _car("other", _line(20.0, -10.0, np.pi / 2, 1.5), movable=False)

    def standing_x(traj):
        still = np.asarray(traj.speed) < 0.3
        return np.asarray(traj.x)[still]

    plain = col.retime_clear(me, other, [me, other], set())
    assert plain is not None and col.pair_collision(_car("me", plain), other) is None
    ok = lambda body, traj: bool(np.all(standing_x(traj) <= 8.0))
    assert not ok(me, plain)  # the least intrusive fix stands nearer the crossing than allowed
    pref = col.retime_clear(me, other, [me, other], set(), wait_ok=ok)
    assert pref is not None and col.pair_collision(_car("me", pref), other) is None and ok(me, pref)
    # nothing passes wait_ok: the least intrusive fix all the same
    assert col.retime_clear(me, other, [me, other], set(), wait_ok=lambda b, t: False) is not None

"""The trainers' shared outer loop (chatdyn.rl.loop): counts, checkpoints, the non-finite stop, JSON lines."""

from __future__ import annotations

import json

import numpy as np
import pytest

from chatdyn.rl.loop import JsonLines, run_iterations


class Boom(Exception):
    pass


def _counter(nan_at=None):
    def step(i):
        loss = np.nan if i + 1 == nan_at else 1.0 / (i + 1)
        return i + 1, {"loss": np.float32(loss), "other": np.nan}  # "other" is not a checked key
    return step


def test_iterations_checkpoints_and_metrics():
    saved, logged = [], []
    carry, hist = run_iterations(_counter(), 0, iteration_of=lambda c: c, save=saved.append, every=3,
                                 finite_keys=("loss",), error=Boom, iterations=7, log=logged.append)
    assert carry == 7 and [m["iteration"] for m in hist] == list(range(1, 8)) and logged == hist
    assert saved == [3, 6, 7]  # every 3, and the last one
    assert hist[1]["loss"] == pytest.approx(0.5) and all(m["wall_s"] >= 0 for m in hist)
    # a resumed count that ends on a multiple saves once
    saved.clear()
    run_iterations(_counter(), 7, iteration_of=lambda c: c, save=saved.append, every=3, finite_keys=("loss",),
                   error=Boom, iterations=2)
    assert saved == [9]
    # no time budget left: nothing runs, nothing is saved
    carry, hist = run_iterations(_counter(), 0, iteration_of=lambda c: c, save=saved.append, every=3,
                                 finite_keys=("loss",), error=Boom, minutes=-1.0)
    assert carry == 0 and hist == [] and saved == [9]


def test_a_non_finite_loss_stops_with_the_last_good_checkpoint_named():
    saved = []
    with pytest.raises(Boom, match=r"^iteration 5: non-finite loss; the last checkpoint in /ck is the last good"):
        run_iterations(_counter(nan_at=5), 0, iteration_of=lambda c: c, save=saved.append, every=2,
                       finite_keys=("loss",), error=Boom, iterations=10, where="/ck")
    assert saved == [2, 4]  # the bad iteration is never saved


def test_json_lines_print_and_append(tmp_path, capsys):
    path = tmp_path / "sub" / "log.jsonl"
    log = JsonLines(path)
    log({"iteration": 1, "loss": 0.5})
    log({"iteration": 2, "loss": 0.25})
    log.close()
    JsonLines(path)({"iteration": 3})  # appends
    rows = [json.loads(x) for x in path.read_text().splitlines()]
    assert [r["iteration"] for r in rows] == [1, 2, 3]
    assert [json.loads(x)["iteration"] for x in capsys.readouterr().out.splitlines()] == [1, 2, 3]
    JsonLines(None)({"iteration": 4})  # no file: printed only
    assert json.loads(capsys.readouterr().out)["iteration"] == 4

"""Command-line config overrides (chatdyn.rl.overrides) as both training scripts use them."""

import importlib.util
from pathlib import Path

import pytest

from chatdyn.pedestrian.ppo import FULL
from chatdyn.rl.overrides import apply_overrides
from chatdyn.vehicle import td3


def test_typed_and_nested_overrides():
    cfg = apply_overrides(td3.CONFIGS["full"], ["uncapped_share=0.35", "env.termination_penalty=-60",
                                                "env.limits.max_lat_accel=0", "env.history=false", "num_envs=64"])
    assert cfg.uncapped_share == 0.35 and cfg.num_envs == 64 and isinstance(cfg.num_envs, int)
    assert cfg.env.termination_penalty == -60.0 and cfg.env.limits.max_lat_accel == 0.0 and cfg.env.history is False
    untouched = td3.CONFIGS["full"]
    assert cfg.env.w_pos == untouched.env.w_pos and cfg.env.limits.max_steer == untouched.env.limits.max_steer
    assert untouched.env.termination_penalty == -200.0  # the original is frozen, not changed in place
    assert apply_overrides(FULL, ["env.max_deviation=3.0"]).env.max_deviation == 3.0
    # tuples: comma-separated, typed as the current items (floats for an empty one); an empty value clears
    ped = apply_overrides(FULL, ["env.clip_time_scales=0.8,1.25", "env.hold_start_speed=true"])
    assert ped.env.clip_time_scales == (0.8, 1.25) and ped.env.hold_start_speed is True
    assert apply_overrides(ped, ["env.clip_time_scales="]).env.clip_time_scales == ()
    hidden = apply_overrides(td3.CONFIGS["full"], ["actor_hidden=256,128"]).actor_hidden
    assert hidden == (256, 128) and all(type(h) is int for h in hidden)


@pytest.mark.parametrize("item,message", [
    ("env.max_devation=3", "has no field 'max_devation'"),
    ("num_envs=many", "num_envs='many' is not a valid int"),
    ("env.history=maybe", "is not a valid bool"),
    ("env=3", "is a nested config"),
    ("num_envs.x=3", "is not a nested config"),
    ("actor_hidden=512,wide", "actor_hidden='512,wide' is not a valid tuple"),
    ("num_envs", "is not FIELD=VALUE"),
])
def test_bad_overrides_name_what_is_wrong(item, message):
    with pytest.raises(ValueError, match=message):
        apply_overrides(td3.CONFIGS["full"], [item])


def _script(name):
    spec = importlib.util.spec_from_file_location(name, Path(__file__).parents[1] / "train" / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_training_scripts_reject_bad_overrides_before_training(tmp_path, capsys):
    with pytest.raises(SystemExit):
        _script("train_pedestrian").main(["--config", "tiny", "--ckpt", str(tmp_path / "p"), "--iterations", "1",
                                          "--env", "max_devation=3"])
    assert "max_devation" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # a known field with a word the env does not know: one line, no traceback
        _script("train_pedestrian").main(["--config", "tiny", "--ckpt", str(tmp_path / "p"), "--iterations", "1",
                                          "--env", "path_start_speed=fast"])
    assert "env config: path_start_speed 'fast'" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="uncaped_share"):
        _script("train_vehicle").main(["--config", "tiny", "--iterations", "10", "--set", "uncaped_share=0.3"])
    assert not (tmp_path / "p").exists()

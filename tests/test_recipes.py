"""training.recipes: the one composition of a run, the recipe recorded in the config, and the
command lines of train and export built on it."""

import argparse
from pathlib import Path

import pytest

from core.spec import generate
from training import export as ex
from training import grid as gr
from training import recipes
from training import train as tr
from training.dqn import DQNConfig
from training.ppo import PPOConfig


@pytest.mark.parametrize("recipe,scenario,mapping", [("ours", 1, "assign"), ("ours", 3, "pack"),
                                                     ("paper", 2, "proposed")])
def test_a_recipe_sets_its_fields_and_is_recorded(recipe, scenario, mapping):
    cfg = recipes.config(recipe, scenario, 6, 3).finalize()
    assert cfg.recipe == recipe and cfg.mapping == mapping
    assert cfg.actor == ("pairs" if recipe == "ours" else "mlp")
    again = PPOConfig.from_dict(cfg.to_dict())
    assert again.recipe == recipe and again.to_dict() == cfg.to_dict()


def test_overrides_come_last_and_the_id_follows_the_config():
    spec = generate(6, 3, seed=0)
    run = recipes.compose("paper", 2, spec, mapping="naive", episodes=4, num_envs=2)
    assert (run.cfg.mapping, run.cfg.episodes, run.cfg.num_envs) == ("naive", 4, 2)
    assert run.id == "s2naive-n6-m3" and run.out() == Path("runs/s2naive-n6-m3")
    hard = generate(6, 3, seed=0, gain_levels="transition")
    assert recipes.compose("ours", 3, hard).id == "hard-s3-n6-m3"
    dqn = recipes.compose("dqn", 1, spec)
    assert isinstance(dqn.cfg, DQNConfig) and dqn.cfg.recipe == "dqn"
    assert dqn.id == "paper-s1-n6-m3-dqn"
    with pytest.raises(ValueError, match="recipe: expected one of"):
        recipes.config("mine", 1, 6, 3)


@pytest.mark.parametrize("fields,recipe", [({"actor": "mlp", "expert": "none"}, "paper"),
                                           ({"actor": "pairs", "expert": "greedy"}, "ours")])
def test_a_config_saved_before_the_field_gets_the_recipe_its_fields_make(fields, recipe):
    saved = PPOConfig.build(scenario=3, n_sensors=6, n_channels=3, **fields).to_dict()
    del saved["recipe"]
    assert PPOConfig.from_dict(saved).recipe == recipe
    old_dqn = DQNConfig().to_dict()
    del old_dqn["recipe"]
    assert DQNConfig.from_dict(old_dqn).recipe == "dqn"


def test_train_and_the_sweep_compose_the_same_run():
    args = tr.build_parser().parse_args(["--scenario", "2", "--sensors", "4", "--channels", "2",
                                         "--episodes", "16", "--set", "bc_envs=4"])
    by_cli = recipes.from_args(args)
    spec = gr.system(gr.GRIDS["paper"], (4, 2))
    by_sweep = recipes.compose("ours", 2, spec, episodes=16, bc_envs=4)
    assert by_cli.cfg.to_dict() == by_sweep.cfg.to_dict() and by_cli.id == by_sweep.id
    dqn = recipes.from_args(tr.build_parser().parse_args(
        ["--scenario", "1", "--sensors", "4", "--channels", "2", "--algo", "dqn"]), "dqn")
    assert dqn.cfg.recipe == "dqn"
    with pytest.raises(SystemExit, match="--set: unknown field 'nope' of PPOConfig"):
        recipes.from_args(tr.build_parser().parse_args(["--scenario", "1", "--set", "nope=1"]))


def test_export_has_its_own_full_help_and_its_errors_carry_its_name(capsys):
    text = ex.build_parser().format_help()
    for option in ("--checkpoint", "--generalist", "--scenario", "--sensors", "--channels",
                   "--recipe", "--system", "--mapping", "--episodes", "--time-budget", "--set",
                   "--run-dir", "--no-progress"):
        assert option in text, option
    with pytest.raises(SystemExit):
        ex.main(["--scenario", "4"])
    assert "python -m training.export: error: argument --scenario" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="python -m training.export: error: give --checkpoint"):
        ex.main([])
    with pytest.raises(SystemExit, match="python -m training.export: error: --scenario: .* not "
                                         "with --checkpoint"):
        ex.main(["--checkpoint", "x.pt", "--scenario", "3"])


def test_the_shared_options_parse_alike_in_train_and_export():
    shared = argparse.ArgumentParser()
    recipes.add_run_options(shared)
    names = {a.dest for a in shared._actions} - {"help"}
    for parser in (tr.build_parser(), ex.build_parser()):
        assert names <= {a.dest for a in parser._actions}

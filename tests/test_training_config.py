"""The learners' configs: one BaseConfig, nested cloning / draws / selection configs, flat and
dotted names on the command line, and the migration of the flat form saved before the nesting
(the shipped cards' ``training.config``)."""

import json
from pathlib import Path

import pytest

pytest.importorskip("torch")

from training import recipes  # noqa: E402
from training import train as tr  # noqa: E402
from training.common import BaseConfig, SelectionConfig  # noqa: E402
from training.dqn import DQNConfig  # noqa: E402
from training.expert import CloningConfig  # noqa: E402
from training.ppo import DrawConfig, PPOConfig  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
NESTED = {"cloning": CloningConfig, "draws": DrawConfig, "selection": SelectionConfig}


def test_both_learners_extend_one_base_and_each_section_is_defined_once():
    assert issubclass(PPOConfig, BaseConfig) and issubclass(DQNConfig, BaseConfig)
    assert PPOConfig.sections() == NESTED and DQNConfig.sections() == {"selection": SelectionConfig}
    names = [n for cls in NESTED.values() for n in cls.__dataclass_fields__]
    top = set(PPOConfig.__dataclass_fields__) | set(DQNConfig.__dataclass_fields__)
    assert len(names) == len(set(names)) and not set(names) & top


@pytest.mark.parametrize("model", ["s2-n10-m5", "hard-s2-n10-m5"])
def test_a_flat_config_saved_before_the_nesting_migrates(model):
    """The training configs of two cards as shipped before the nesting (tests/data, kept from
    d4903ed: the shipped models have since been retrained)."""
    flat = json.loads((ROOT / "tests" / "data" / f"flat-config-{model}.json").read_text())
    assert "bc_rounds" in flat and "cloning" not in flat  # saved before the nesting
    cfg = PPOConfig.from_dict(flat)
    for key, value in flat.items():
        try:
            section, name = PPOConfig.path(key)
        except KeyError:
            continue  # a field since removed: ignored, as before
        got = getattr(getattr(cfg, section) if section else cfg, name)
        assert (list(got) if isinstance(got, tuple) else got) == value, key
    assert cfg.cloning.expert == flat["expert"] and cfg.selection.eval_every == flat["eval_every"]
    again = PPOConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))  # the nested form
    assert again == cfg


def test_set_reaches_nested_fields_by_dotted_or_flat_name():
    args = tr.build_parser().parse_args(
        ["--scenario", "2", "--set", "cloning.bc_rounds=3", "--set", "bc_envs=5",
         "--set", "selection.eval_every=7", "--set", "families=[\"paper\"]"])
    cfg = recipes.from_args(args).cfg
    assert (cfg.cloning.bc_rounds, cfg.cloning.bc_envs, cfg.selection.eval_every) == (3, 5, 7)
    assert cfg.draws.families == ("paper",)
    dqn = recipes.from_args(tr.build_parser().parse_args(
        ["--scenario", "1", "--algo", "dqn", "--set", "eval_slots=9"]), algo="dqn").cfg
    assert dqn.selection.eval_slots == 9
    for bad in ("cloning.nope=1", "cloning=1", "nope=1"):
        with pytest.raises(SystemExit, match="--set"):
            recipes.from_args(tr.build_parser().parse_args(["--scenario", "2", "--set", bad]))
    with pytest.raises(TypeError, match="unknown field"):
        PPOConfig.build(nope=1)

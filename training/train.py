"""Train an allocator: ``python -m training.train --scenario S --sensors N --channels M``.

Examples::

    python -m training.train --scenario 3                 # (10,5), the project's recipe
    python -m training.train --scenario 3 --sensors 10 --channels 5 --out runs/s3-n10-m5
    python -m training.train --scenario 1 --recipe paper  # the paper's: flat MLP, pure PPO
    python -m training.train --scenario 2 --system hard.json --time-budget 20
    python -m training.train --scenario 2 --mapping naive --sensors 10 --channels 5
    python -m training.train --scenario 1 --algo dqn --sensors 6 --channels 3
    python -m training.train ... --out runs/x --resume      # continue a killed run exactly
    python -m training.train --scenario 3 --generalist --sensors 6:50 --channels 2:25

``--generalist`` trains one actor across systems (training.generalist): every update draws a
fresh generated system, N and M from the ``LO:HI`` ranges of ``--sensors`` / ``--channels``,
the sensor-to-channel ratio from ``--scr``, the channel family from ``--families``; the run
folder is ``runs/generalist-sS`` and ``python -m training.export --checkpoint`` ships it as
``models/generalist-sS`` for baking.

Recipes: ``ours`` (default) is the structured actor (``actor=pairs``), an expert start cloned
from the greedy (``expert=greedy``), then PPO fine-tuning, with the ``assign`` mapping in
Scenario 1 and ``pack`` in Scenarios 2 and 3; ``paper`` is the paper's flat MLP, paper
mappings and pure PPO (Table II with the documented deviations). ``--mapping`` and ``--set``
override either.

The run folder gets ``config.json``, ``system.json``, ``metrics.jsonl`` (one record per
update) and ``checkpoint.pt`` (atomic; ``--resume`` continues from it bit for bit).
Any PPOConfig / DQNConfig field can be overridden with ``--set field=value``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from functools import partial
from pathlib import Path

from core.cli import user_errors
from core.mapping import MAPPINGS
from core.spec import GAIN_LEVEL_PRESETS, SystemSpec
from training.common import generalist_id, is_hard, load_or_generate, model_id, recipe_of

RECIPES = ("ours", "paper")
DEFAULT_SENSORS, DEFAULT_CHANNELS = 10, 5
OURS_EPISODES = 800  # PPO fine-tuning after the expert start (the paper's E is from scratch)


def recipe_fields(recipe: str, scenario: int) -> dict:
    """PPOConfig fields of a recipe (before ``--mapping`` / ``--set`` overrides)."""
    if recipe == "paper":
        return {"actor": "mlp", "expert": "none", "mapping": "proposed"}
    # Both mappings start exactly at the greedy (training.actors' priors): one cloning round
    # checks pack's; assign's clone targets (+-1 per pair) would only pull it off the prior.
    return {"actor": "pairs", "expert": "greedy", "mapping": "assign" if scenario == 1 else "pack",
            "episodes": OURS_EPISODES, "init_std": 0.02, "actor_lr": 3e-5, "critic_warmup": 20,
            "bc_rounds": 0 if scenario == 1 else 1, "eval_every": 10, "eval_slots": 1000}


def _coerce(cls, key: str, value: str):
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if key not in fields:
        raise SystemExit(f"--set: unknown field {key!r} of {cls.__name__}")
    default = getattr(cls(), key)
    if isinstance(default, bool):
        return value.lower() in ("1", "true", "yes")
    if isinstance(default, tuple):
        return tuple(json.loads(value))
    return type(default)(value)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m training.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", type=int, required=True, choices=(1, 2, 3))
    p.add_argument("--sensors", default=None, help=f"N (default {DEFAULT_SENSORS}, or the "
                   "--system's); with --generalist a range LO:HI (default 6:50)")
    p.add_argument("--channels", default=None, help=f"M (default {DEFAULT_CHANNELS}); with "
                   "--generalist a range LO:HI (default 2:25)")
    p.add_argument("--generalist", action="store_true",
                   help="train one actor across drawn systems (recipe ours only)")
    p.add_argument("--scr", default="1.5:3", help="--generalist: range of N / M (LO:HI)")
    p.add_argument("--families", default="paper,transition",
                   help="--generalist: channel families, comma-separated")
    p.add_argument("--recipe", default="ours", choices=RECIPES,
                   help="ours: structured actor + expert start + PPO; paper: flat MLP, pure PPO")
    p.add_argument("--system", help="system spec JSON (default: core.spec.generate)")
    p.add_argument("--system-seed", type=int, default=0, help="seed of the generated system")
    p.add_argument("--mapping", default=None, choices=MAPPINGS,
                   help="virtual action mapping (default: the recipe's)")
    p.add_argument("--algo", default="ppo", choices=("ppo", "dqn"))
    p.add_argument("--episodes", type=int, default=None,
                   help=f"E (0 = Table II; default: Table II for paper, {OURS_EPISODES} for ours)")
    p.add_argument("--time-budget", type=float, default=None, metavar="MINUTES",
                   help="stop cleanly after this many minutes (checkpoint written, best actor "
                        "kept; --resume continues)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-envs", type=int, default=None)
    p.add_argument("--out", help="run folder (default runs/<id>)")
    p.add_argument("--resume", action="store_true", help="continue from --out/checkpoint.pt")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a config field (repeatable)")
    p.add_argument("--stop-after", type=int, default=None,
                   help="stop after this many updates (tests: simulate a kill)")
    p.add_argument("--no-progress", action="store_true")
    return p


def _number(text: str, kind, flag: str):
    try:
        return kind(text)
    except ValueError:
        raise ValueError(f"{flag}: expected a number, got {text!r}") from None


def _range(text: str, kind, flag: str) -> tuple:
    lo, sep, hi = text.partition(":")
    lo, hi = _number(lo, kind, flag), _number(hi if sep else lo, kind, flag)
    if not 0 < lo <= hi:
        raise ValueError(f"{flag}: expected LO:HI with 0 < LO <= HI, got {text!r}")
    return lo, hi


def generalist_fields(args) -> dict:
    """PPOConfig fields of ``--generalist`` from its range options."""
    families = tuple(f.strip() for f in args.families.split(",") if f.strip())
    unknown = [f for f in families if f not in GAIN_LEVEL_PRESETS]
    if unknown or not families:
        raise ValueError(f"--families: expected names of {sorted(GAIN_LEVEL_PRESETS)}, got "
                         f"{args.families!r}")
    return {"generalist": True, "families": families,
            "sensors_range": _range(args.sensors or "6:50", int, "--sensors"),
            "channels_range": _range(args.channels or "2:25", int, "--channels"),
            "scr_range": _range(args.scr, float, "--scr")}


def resolve_size(args) -> None:
    """Fill ``--sensors`` / ``--channels`` from ``--system`` or the defaults."""
    for flag in ("sensors", "channels"):
        if getattr(args, flag) is not None:
            setattr(args, flag, _number(getattr(args, flag), int, f"--{flag}"))
    if args.system and (args.sensors is None or args.channels is None):
        spec = SystemSpec.load(args.system)
        args.sensors = spec.n_sensors if args.sensors is None else args.sensors
        args.channels = spec.n_channels if args.channels is None else args.channels
    args.sensors = DEFAULT_SENSORS if args.sensors is None else args.sensors
    args.channels = DEFAULT_CHANNELS if args.channels is None else args.channels


def main(argv=None) -> dict:
    return run(build_parser().parse_args(argv))


def run(args) -> dict:
    """Train from parsed arguments; bad systems and settings exit with one ``error:`` line."""
    with user_errors(args.system):
        return _run(args)


def _run(args) -> dict:
    if args.generalist:
        return _run_generalist(args)
    resolve_size(args)
    if args.algo == "dqn":
        from training.dqn import DQNConfig as Config, train
        if args.scenario != 1:
            raise SystemExit("--algo dqn: the DQN benchmark is for scenario 1 only")
        fields = {"episodes": args.episodes or 0}
    else:
        from training.ppo import PPOConfig as Config, train
        fields = recipe_fields(args.recipe, args.scenario)
        if args.mapping is not None:
            fields["mapping"] = args.mapping
        if args.episodes is not None:
            fields["episodes"] = args.episodes
    cfg = Config(scenario=args.scenario, n_sensors=args.sensors, n_channels=args.channels,
                 seed=args.seed, **_overrides(Config, fields, args))
    spec = load_or_generate(args.system, args.sensors, args.channels, args.system_seed)
    if args.algo == "dqn":
        tag = model_id(1, args.sensors, args.channels, recipe="paper", hard=is_hard(spec)) + "-dqn"
    else:
        tag = model_id(args.scenario, args.sensors, args.channels, cfg.mapping,
                       recipe_of(cfg), is_hard(spec))
    return _train(train, cfg, spec, args, tag)


def _overrides(config_cls, fields: dict, args) -> dict:
    for item in args.set:
        key, _, value = item.partition("=")
        fields[key] = _coerce(config_cls, key, value)
    if args.num_envs is not None:
        fields["num_envs"] = args.num_envs
    return fields


def _run_generalist(args) -> dict:
    from training.generalist import Generalist, reference_system
    from training.ppo import PPOConfig, train
    if args.algo != "ppo" or args.recipe != "ours" or args.system:
        raise ValueError("--generalist: trains recipe 'ours' with PPO on drawn systems (no "
                         "--algo dqn, --recipe paper or --system)")
    fields = recipe_fields("ours", args.scenario)
    if args.episodes is not None:
        fields["episodes"] = args.episodes
    fields.update(generalist_fields(args))
    cfg = PPOConfig(scenario=args.scenario, seed=args.seed, **_overrides(PPOConfig, fields, args))
    spec = reference_system(cfg.finalize())
    cfg.n_sensors, cfg.n_channels = spec.n_sensors, spec.n_channels
    return _train(partial(train, algorithm=Generalist), cfg, spec, args,
                  generalist_id(args.scenario))


def _train(train, cfg, spec, args, tag: str) -> dict:
    out = Path(args.out or f"runs/{tag}")
    budget = None if args.time_budget is None else 60.0 * args.time_budget
    result = train(cfg, spec, out, resume=args.resume, stop_after=args.stop_after,
                   progress=not args.no_progress, time_budget_s=budget)
    print(json.dumps({"out": str(out), "update": result["update"],
                      "avg_sum_mse": result["last"].get("avg_sum_mse"),
                      "stopped": result["stopped"], "wall_s": round(result["wall_s"], 2)}))
    return result


if __name__ == "__main__":
    main(sys.argv[1:])

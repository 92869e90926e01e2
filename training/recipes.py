"""The recipes, and the one place where a training run is composed from one.

A recipe is a named set of config fields over a learner's defaults:

- ``ours``: the structured actor (``actor=pairs``), an expert start cloned from the greedy
  (``expert=greedy``), then PPO fine-tuning, with the ``assign`` mapping in Scenario 1 and
  ``pack`` in Scenarios 2 and 3 (``OURS_EPISODES`` PPO episodes after the start); with
  ``--mapping choice`` (Scenarios 2, 3) the start is cloned from that mapping's own expert
  (``CHOICE_CLONING``);
- ``paper``: the paper's flat MLP, its mappings and pure PPO for its E episodes (Table II with
  the documented deviations);
- ``dqn``: the paper's DQN benchmark (Scenario 1, the enumerated assignment).

:func:`compose` turns a recipe, a scenario, a system and overrides into a :class:`Run`: the
learner's ``train``, its config with ``recipe`` set (the config records which recipe made it;
the exported model's id and card are read from there), the system and the run's id. Everyone
who trains composes here: ``training.train``, ``training.export`` (which trains first when
given no checkpoint), ``training.sweep``'s cells and ``benchmarks/ablation.py``.
:func:`add_run_options` and :func:`from_args` are the command-line side that train and export
share.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from core.mapping import MAPPINGS
from core.spec import GAIN_LEVEL_PRESETS, SystemSpec
from training.common import generalist_id, is_hard, load_or_generate, model_id, paper_episodes

RECIPES = ("ours", "paper", "dqn")
CLI_RECIPES = ("ours", "paper")  # --recipe; the DQN's is --algo dqn
OURS_EPISODES = 800  # PPO fine-tuning after the expert start (the paper's E is from scratch)
#: ours with the ``choice`` mapping: its expert and a cloning long enough to learn the choice
CHOICE_CLONING = {"expert": "choice", "bc_rounds": 8, "bc_envs": 16, "bc_grad_steps": 600}
DEFAULT_SENSORS, DEFAULT_CHANNELS = 10, 5


def recipe_fields(recipe: str, scenario: int) -> dict:
    """Config fields of ``recipe`` in ``scenario`` (before any override)."""
    if recipe == "paper":
        return {"actor": "mlp", "expert": "none", "mapping": "proposed"}
    if recipe == "dqn":
        return {}
    if recipe != "ours":
        raise ValueError(f"recipe: expected one of {RECIPES}, got {recipe!r}")
    # Both mappings start exactly at the greedy (training.actors' priors): one cloning round
    # checks pack's; assign's clone targets (+-1 per pair) would only pull it off the prior.
    return {"actor": "pairs", "expert": "greedy", "mapping": "assign" if scenario == 1 else "pack",
            "episodes": OURS_EPISODES, "init_std": 0.02, "actor_lr": 3e-5, "critic_warmup": 20,
            "bc_rounds": 0 if scenario == 1 else 1, "eval_every": 10, "eval_slots": 1000}


def default_episodes(recipe: str, n_sensors: int, n_channels: int) -> int:
    """Training episodes of ``recipe`` at (N, M): ``OURS_EPISODES`` for ours, else the
    paper's E (Table II)."""
    return OURS_EPISODES if recipe == "ours" else paper_episodes(n_sensors, n_channels)


def learner(recipe: str):
    """(config class, ``train`` function) of the algorithm of ``recipe``."""
    if recipe == "dqn":
        from training.dqn import DQNConfig, train
        return DQNConfig, train
    from training.ppo import PPOConfig, train
    return PPOConfig, train


def config(recipe: str, scenario: int, n_sensors: int, n_channels: int, *,
           mapping: str | None = None, episodes: int | None = None, seed: int = 0,
           **overrides):
    """The (not yet finalised) config of ``recipe``: its fields, then ``mapping`` and
    ``episodes`` where given, then ``overrides`` (any config field)."""
    config_cls, _ = learner(recipe)
    fields = recipe_fields(recipe, scenario)
    if mapping is not None:
        fields["mapping"] = mapping
    if recipe == "ours" and mapping == "choice":
        fields.update(CHOICE_CLONING)
    if episodes is not None:
        fields["episodes"] = episodes
    fields.update(overrides)
    return config_cls.build(recipe=recipe, scenario=scenario, n_sensors=n_sensors,
                            n_channels=n_channels, seed=seed, **fields)


def run_id(cfg, spec: SystemSpec) -> str:
    """The id of a run of ``cfg`` on ``spec``: its model's (``model_id``), ``-dqn`` last for
    the DQN's."""
    if cfg.recipe == "dqn":
        return model_id(1, cfg.n_sensors, cfg.n_channels, recipe="paper", hard=is_hard(spec)) + \
            "-dqn"
    return model_id(cfg.scenario, cfg.n_sensors, cfg.n_channels, cfg.mapping, cfg.recipe,
                    is_hard(spec))


@dataclass(frozen=True)
class Run:
    """A composed training run: the learner's ``train``, its config, its system and id."""

    train: Callable
    cfg: object
    spec: SystemSpec
    id: str

    def __call__(self, out=None, **options) -> dict:
        """Train into ``out`` (default ``runs/<id>``); ``options`` go to the learner's
        ``train`` (``resume``, ``stop_after``, ``progress``, ``time_budget_s``)."""
        return self.train(self.cfg, self.spec, self.out(out), **options)

    def out(self, out=None) -> Path:
        return Path(out or f"runs/{self.id}")


def compose(recipe: str, scenario: int, spec: SystemSpec, *, mapping: str | None = None,
            episodes: int | None = None, seed: int = 0, **overrides) -> Run:
    """The run of ``recipe`` on ``spec`` (:func:`config` for the arguments)."""
    cfg = config(recipe, scenario, spec.n_sensors, spec.n_channels, mapping=mapping,
                 episodes=episodes, seed=seed, **overrides)
    return Run(learner(recipe)[1], cfg, spec, run_id(cfg, spec))


def compose_generalist(scenario: int, *, episodes: int | None = None, seed: int = 0,
                       **overrides) -> Run:
    """One actor of recipe ``ours`` across drawn systems (``training.generalist``);
    ``overrides`` hold the ranges (:func:`generalist_fields`). Its spec is the reference
    system of the draws, whose N and M the config takes."""
    from functools import partial

    from training.generalist import Generalist, reference_system
    from training.ppo import PPOConfig, train
    fields = recipe_fields("ours", scenario)
    if overrides.get("mapping") == "choice":
        fields.update(CHOICE_CLONING)
    if episodes is not None:
        fields["episodes"] = episodes
    fields.update(overrides)
    cfg = PPOConfig.build(recipe="ours", scenario=scenario, seed=seed, **fields)
    spec = reference_system(cfg.finalize())
    cfg.n_sensors, cfg.n_channels = spec.n_sensors, spec.n_channels
    return Run(partial(train, algorithm=Generalist), cfg, spec, generalist_id(scenario))


# ------------------------------------------------------------------- the command line


def add_run_options(p, *, scenario_required: bool = True, generalist: bool = True,
                    system_help: str = "system spec JSON (default: core.spec.generate)") -> None:
    """The options of a run to train (``training.train``'s; ``training.export``'s when it
    trains first), on the parser or argument group ``p``."""
    p.add_argument("--scenario", type=int, required=scenario_required, choices=(1, 2, 3))
    ranged = generalist and "; with --generalist a range LO:HI"
    p.add_argument("--sensors", default=None, help=f"N (default {DEFAULT_SENSORS}, or the "
                   "--system's)" + (f"{ranged} (default 6:50)" if ranged else ""))
    p.add_argument("--channels", default=None, help=f"M (default {DEFAULT_CHANNELS})" +
                   (f"{ranged} (default 2:25)" if ranged else ""))
    p.add_argument("--recipe", default="ours", choices=CLI_RECIPES,
                   help="ours: structured actor + expert start + PPO; paper: flat MLP, pure PPO")
    p.add_argument("--system", help=system_help)
    p.add_argument("--system-seed", type=int, default=0, help="seed of the generated system")
    p.add_argument("--mapping", default=None, choices=MAPPINGS,
                   help="virtual action mapping (default: the recipe's)")
    p.add_argument("--episodes", type=int, default=None,
                   help=f"E (0 = Table II; default: Table II for paper, {OURS_EPISODES} for ours)")
    p.add_argument("--time-budget", type=float, default=None, metavar="MINUTES",
                   help="stop cleanly after this many minutes (checkpoint written, best actor "
                        "kept; a resumed run continues)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--num-envs", type=int, default=None)
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a config field (repeatable)")
    p.add_argument("--no-progress", action="store_true")


def parse_sets(config_cls, items: list[str], num_envs: int | None = None) -> dict:
    """The overrides of ``--set FIELD=VALUE`` options (and ``--num-envs``), typed by the
    field's default. A nested config's field is named dotted (``cloning.bc_rounds``) or by its
    own name (``bc_rounds``; ``ConfigDict.path``)."""
    out = {}
    for item in items:
        key, _, value = item.partition("=")
        try:
            default = config_cls().get(key)
        except KeyError:
            raise SystemExit(f"--set: unknown field {key!r} of {config_cls.__name__}") from None
        if dataclasses.is_dataclass(default):
            raise SystemExit(f"--set: {key!r} is a nested config; set its fields "
                             f"({key}.FIELD=VALUE)")
        if isinstance(default, bool):
            out[key] = value.lower() in ("1", "true", "yes")
        elif isinstance(default, tuple):
            out[key] = tuple(json.loads(value))
        else:
            out[key] = type(default)(value)
    if num_envs is not None:
        out["num_envs"] = num_envs
    return out


def from_args(args, algo: str = "ppo") -> Run:
    """The run named by the parsed :func:`add_run_options` (``algo`` "dqn": the DQN's)."""
    resolve_size(args)
    recipe = "dqn" if algo == "dqn" else args.recipe
    if recipe == "dqn" and args.scenario != 1:
        raise SystemExit("--algo dqn: the DQN benchmark is for scenario 1 only")
    overrides = parse_sets(learner(recipe)[0], args.set, args.num_envs)
    spec = load_or_generate(args.system, args.sensors, args.channels, args.system_seed)
    if recipe == "dqn":
        return compose("dqn", 1, spec, episodes=args.episodes or 0, seed=args.seed, **overrides)
    return compose(recipe, args.scenario, spec, mapping=args.mapping, episodes=args.episodes,
                   seed=args.seed, **overrides)


def generalist_from_args(args) -> Run:
    """The generalist run of ``training.train --generalist``'s parsed options."""
    from training.ppo import PPOConfig
    if args.algo != "ppo" or args.recipe != "ours" or args.system:
        raise ValueError("--generalist: trains recipe 'ours' with PPO on drawn systems (no "
                         "--algo dqn, --recipe paper or --system)")
    fields = generalist_fields(args)
    fields.update(parse_sets(PPOConfig, args.set, args.num_envs))
    return compose_generalist(args.scenario, episodes=args.episodes, seed=args.seed, **fields)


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


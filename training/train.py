"""Train an allocator: ``python -m training.train --scenario S --sensors N --channels M``.

Examples::

    python -m training.train --scenario 3 --sensors 10 --channels 5 --out runs/s3-n10-m5
    python -m training.train --scenario 2 --mapping naive --sensors 10 --channels 5
    python -m training.train --scenario 1 --algo dqn --sensors 6 --channels 3
    python -m training.train ... --out runs/x --resume      # continue a killed run exactly

The run folder gets ``config.json``, ``system.json``, ``metrics.jsonl`` (one record per
update) and ``checkpoint.pt`` (atomic; ``--resume`` continues from it bit for bit).
Any PPOConfig / DQNConfig field can be overridden with ``--set field=value``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from training.common import load_or_generate, model_id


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
    p.add_argument("--sensors", type=int, required=True, help="N")
    p.add_argument("--channels", type=int, required=True, help="M")
    p.add_argument("--system", help="system spec JSON (default: core.spec.generate)")
    p.add_argument("--system-seed", type=int, default=0, help="seed of the generated system")
    p.add_argument("--mapping", default="proposed", choices=("proposed", "naive"))
    p.add_argument("--algo", default="ppo", choices=("ppo", "dqn"))
    p.add_argument("--episodes", type=int, default=0, help="E (0 = Table II)")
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


def main(argv=None) -> dict:
    args = build_parser().parse_args(argv)
    if args.algo == "dqn":
        from training.dqn import DQNConfig as Config, train
        if args.scenario != 1:
            raise SystemExit("--algo dqn: the DQN benchmark is for scenario 1 only")
    else:
        from training.ppo import PPOConfig as Config, train
    overrides = {}
    for item in args.set:
        key, _, value = item.partition("=")
        overrides[key] = _coerce(Config, key, value)
    if args.num_envs is not None:
        overrides["num_envs"] = args.num_envs
    cfg = Config(scenario=args.scenario, n_sensors=args.sensors, n_channels=args.channels,
                 seed=args.seed, episodes=args.episodes, **overrides)
    if args.algo == "ppo":
        cfg.mapping = args.mapping
    tag = model_id(args.scenario, args.sensors, args.channels, args.mapping)
    out = Path(args.out or f"runs/{tag}{'-dqn' if args.algo == 'dqn' else ''}")
    spec = None
    if not (args.resume and (out / "checkpoint.pt").exists()):
        spec = load_or_generate(args.system, args.sensors, args.channels, args.system_seed)
    result = train(cfg, spec, out, resume=args.resume, stop_after=args.stop_after,
                   progress=not args.no_progress)
    print(json.dumps({"out": str(out), "update": result["update"],
                      "avg_sum_mse": result["last"].get("avg_sum_mse"),
                      "wall_s": round(result["wall_s"], 2)}))
    return result


if __name__ == "__main__":
    main(sys.argv[1:])

"""The ``choice`` mapping's search with and without a learner: which sensors' visit-first plans
to check.

    python benchmarks/visit_first.py                                   # (10,5), S2, clones one
    python benchmarks/visit_first.py --scenario 3 --model hard-s3-n10-m5 --top 1 3

On ``generate(N, M, seed, gain_levels="transition")``. Rows: the greedy; the choice teacher
(``core.teacher.ChoiceTeacher``: the greedy's plan and every sensor's visit-first plan, by
exact one-slot cost); then for each K of ``--top``, the ``choice`` mapping with the K sensors
of highest urgency (no learner: the greedy's own order names them) and with the K sensors a
learner scores highest. The learner is a shipped ``choice`` model (``--model``) or one cloned
here from the teacher (``training.expert.clone`` with the recipe's ``CHOICE_CLONING``,
next-slot features). All are evaluated on the same random numbers (``core.evaluate``,
``--slots`` x 4 runs, seed 12345).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.evaluate import evaluate_policy  # noqa: E402
from core.mapping import map_choice  # noqa: E402
from core.plant import CostTable  # noqa: E402
from core.policies import make_policy  # noqa: E402
from core.spec import generate  # noqa: E402
from core.teacher import ChoiceTeacher  # noqa: E402


def cloned_scores(spec, scenario: int):
    """A ``choice`` learner cloned here: (aoi, csi) -> scores (B, N)."""
    from training.common import set_torch_threads
    from training.evaluate import torch_mean_fn
    from training.expert import clone
    from training.ppo import make_actor
    from training.recipes import config

    set_torch_threads(1)
    cfg = config("ours", scenario, spec.n_sensors, spec.n_channels, mapping="choice",
                 next_slot_features=True).finalize()
    actor = make_actor(cfg, spec)
    out = clone(actor, [spec], cfg, seed=0, progress=True)
    print(f"cloned: {out['rounds']} rounds, {out['states']} states, loss {out['loss']:.3f}, "
          f"{out['wall_s']:.0f} s", flush=True)
    return torch_mean_fn(actor)


def model_scores(model: str, spec, scenario: int):
    """A shipped ``choice`` model's scores, checked against the system asked for."""
    import json

    from core.artifact import open_session
    folder = Path(__file__).resolve().parents[1] / "models" / model
    card = json.loads((folder / "card.json").read_text())
    if (card["mapping"], card["scenario"]) != ("choice", scenario) or \
            card["system"] != json.loads(spec.to_json()):
        raise SystemExit(f"--model: {model} is not a scenario-{scenario} 'choice' actor of "
                         "this system")
    session = open_session(folder / "actor.onnx")
    return lambda aoi, csi: session.run(["action"], {"aoi": aoi, "csi": csi})[0]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sensors", type=int, default=10)
    p.add_argument("--channels", type=int, default=5)
    p.add_argument("--seed", type=int, default=0, help="the system's generate() seed")
    p.add_argument("--scenario", type=int, default=2, choices=(2, 3))
    p.add_argument("--model", help="a shipped 'choice' model of this system (default: clone)")
    p.add_argument("--top", type=int, nargs="+", default=[1, 2, 3, 5],
                   help="K: the sensors whose visit-first plans the mapping checks")
    p.add_argument("--slots", type=int, default=2000)
    args = p.parse_args()
    n, m, s = args.sensors, args.channels, args.scenario
    spec = generate(n, m, seed=args.seed, gain_levels="transition")
    costs = CostTable(spec.plant_matrices())
    learnt = model_scores(args.model, spec, s) if args.model else cloned_scores(spec, s)

    def searched(k, score):
        def policy(aoi, csi, slot=0):
            return map_choice(score(aoi, csi), s, n, m, csi, spec.radio, aoi, costs, choices=k)
        return policy

    def learner(aoi, csi):
        return learnt(aoi.astype(np.float32), csi.astype(np.float32))

    policies = [("greedy", make_policy("greedy", spec, s, costs)),
                ("choice teacher (every sensor)", ChoiceTeacher(spec, s, costs))]
    def urgency(aoi, csi):
        return costs.weights(aoi)

    for k in args.top:
        policies += [(f"K = {k}, the most urgent", searched(k, urgency)),
                     (f"K = {k}, the learner's", searched(k, learner))]
    print(f"\n| `generate({n}, {m}, {args.seed}, transition)`, S{s} | avg sum MSE [95% CI] | "
          "/ greedy | ms a slot of the 4 runs |\n|---|---|---|---|")
    greedy_mean = None
    for name, policy in policies:
        start = time.perf_counter()
        r = evaluate_policy(spec, s, policy, slots=args.slots, seed=12345, num_envs=4)
        ms = (time.perf_counter() - start) / args.slots * 1e3
        greedy_mean = r.mean if greedy_mean is None else greedy_mean
        print(f"| {name} | {r.mean:.3f} [{r.ci95[0]:.3f}, {r.ci95[1]:.3f}] | "
              f"{r.mean / greedy_mean:.4f} | {ms:.2f} |", flush=True)


if __name__ == "__main__":
    main()

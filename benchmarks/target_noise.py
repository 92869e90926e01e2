"""How precisely must a learner reproduce its expert's ``pack`` targets? Noise on the targets
against the expert's one-slot gain over the greedy.

    python benchmarks/target_noise.py                                  # (10,5), the teacher
    python benchmarks/target_noise.py --sensors 3 --channels 1 --seed 2 --expert optimum
    python benchmarks/target_noise.py --model m/models/hard-s2-n10-m5   # and a pack learner's

On ``generate(N, M, seed, gain_levels="transition")``, Scenario 2: the expert (the one-slot
teacher, ``core.teacher``, or the exact optimum, ``core.optimal`` with the AoI capped at
``--aoi-cap``) is rolled out (16 envs, ``--slots`` slots) and labels its own states; its plans
are explained as ``pack`` virtual actions (``training.expert.expert_targets``, the cloning's
targets). Gaussian noise of each ``--noise`` standard deviation is added to the targets'
priorities (or to every entry), the noisy actions are mapped back, and each row reports the
share of states whose plan is still the expert's and the mean exact expected cost of the next
slot (``core.plant.CostTable.expected_next``), as a ratio to the greedy's and as the share of
the expert's one-slot gain over the greedy that is kept. A learner regressed on the targets
with errors of that size keeps about that much of what the expert finds in one slot.
``--model DIR`` (a ``pack`` actor's model folder for that system; the learner shipped as
``hard-s2-n10-m5`` before the ``choice`` mapping: ``mkdir m && git archive f9482fd
models/hard-s2-n10-m5 | tar -x -C m``) adds its own row: the
root-mean-square error of its priorities against the targets (less each state's mean error:
a common shift scales the weights alike), and its plans' agreement and
one-slot cost on the same states.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.access import failure_of  # noqa: E402
from core.env import RemoteEstimationVectorEnv, split_observation  # noqa: E402
from core.mapping import to_allocation  # noqa: E402
from core.plant import CostTable  # noqa: E402
from core.policies import make_policy  # noqa: E402
from core.spec import generate  # noqa: E402
from training.expert import Optimum, expert_targets, make_expert  # noqa: E402
from training.ppo import PPOConfig  # noqa: E402


def same_plan(a, b) -> np.ndarray:
    """(B,) bool: the same channels and powers within 0.1% (the cap's powers are continuous)."""
    return (a.channel == b.channel).all(-1) & np.isclose(a.power, b.power, rtol=1e-3).all(-1)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sensors", type=int, default=10)
    p.add_argument("--channels", type=int, default=5)
    p.add_argument("--seed", type=int, default=0, help="the system's generate() seed")
    p.add_argument("--expert", choices=("teacher", "optimum"), default="teacher")
    p.add_argument("--aoi-cap", type=int, default=12, help="the optimum's AoI cap")
    p.add_argument("--slots", type=int, default=64, help="slots of the expert's rollouts")
    p.add_argument("--noise", type=float, nargs="+", default=[0.001, 0.003, 0.01, 0.03])
    p.add_argument("--model", help="a pack actor's model folder (actor.onnx, card.json) of "
                                    "this system")
    args = p.parse_args()
    n, m = args.sensors, args.channels
    spec = generate(n, m, seed=args.seed, gain_levels="transition")
    costs = CostTable(spec.plant_matrices())
    if args.expert == "optimum":
        from core.optimal import CappedMDP
        expert = Optimum(CappedMDP(spec, 2, args.aoi_cap, costs=costs))
    else:
        cfg = PPOConfig.build(scenario=2, n_sensors=n, n_channels=m, mapping="pack",
                              actor="pairs", expert="teacher",
                              teacher_rollout_slots=0).finalize()
        expert = make_expert(cfg, spec, costs)
    env = RemoteEstimationVectorEnv(spec, 2, num_envs=16, mapping="pack",
                                    episode_length=None, seed=77)
    obs, _ = env.reset()
    states = []
    for _ in range(args.slots):
        aoi, csi = split_observation(obs, n, m)
        states.append((aoi, csi))
        obs, *_ = env.step_allocation(expert(aoi, csi))
    aoi = np.concatenate([s[0] for s in states])
    csi = np.concatenate([s[1] for s in states])
    want = expert(aoi, csi)

    def cost(allocation) -> float:
        return float(costs.expected_next(aoi, failure_of(2, csi, allocation,
                                                         spec.radio)).mean())

    greedy, best = cost(make_policy("greedy", spec, 2, costs)(aoi, csi)), cost(want)
    target = expert_targets(expert, 2, "pack", spec, aoi, csi, want).reshape(len(aoi), n, m + 2)
    rng = np.random.default_rng(0)
    print(f"`generate({n}, {m}, {args.seed}, transition)`, Scenario 2, the {args.expert}'s "
          f"{len(aoi)} states: one-slot cost greedy {greedy:.4f}, {args.expert} {best:.4f} "
          f"({best / greedy:.4f}x)\n")
    print("| noise sd | on | plan kept | one-slot cost / greedy | expert's gain kept |")
    print("|---|---|---|---|---|")
    for sd in [0.0, *args.noise]:
        for where, dims in (("priorities", slice(0, 1)), ("every entry", slice(None))):
            noisy = target.copy()
            noisy[..., dims] += rng.normal(0.0, sd, noisy[..., dims].shape)
            back = to_allocation(2, noisy.reshape(len(aoi), -1), n, m, spec.radio.p_max_w,
                                 "pack", csi=csi, radio=spec.radio)
            c = cost(back)
            print(f"| {sd:g} | {where} | {same_plan(back, want).mean():.3f} | "
                  f"{c / greedy:.4f} | {(greedy - c) / (greedy - best):.2f} |")
            if sd == 0.0:
                break
    if args.model:
        import json

        from core.artifact import open_session
        folder = Path(args.model)
        if json.loads((folder / "card.json").read_text())["mapping"] != "pack":
            raise SystemExit(f"--model: {folder} is not a 'pack' actor")
        session = open_session(folder / "actor.onnx")
        action = session.run(["action"], {"aoi": aoi.astype(np.float32),
                                          "csi": csi.astype(np.float32)})[0]
        error = action.reshape(target.shape)[..., 0] - target[..., 0]
        # a common shift of a state's priorities scales its weights alike: not an error
        rms = float(np.sqrt(np.mean((error - error.mean(-1, keepdims=True)) ** 2)))
        back = to_allocation(2, action, n, m, spec.radio.p_max_w, "pack", csi=csi,
                             radio=spec.radio)
        c = cost(back)
        print(f"| `{folder.name}` (priorities' RMS error {rms:.4f}, shift removed) | "
              "its own actions | "
              f"{same_plan(back, want).mean():.3f} | {c / greedy:.4f} | "
              f"{(greedy - c) / (greedy - best):.2f} |")


if __name__ == "__main__":
    main()

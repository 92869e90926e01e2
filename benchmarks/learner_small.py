"""Expert iteration on small systems: optimum / greedy / teacher / learner, exact.

    python benchmarks/learner_small.py [--seeds 0 1 2 3 4] [--rounds 6] [--grad-steps 600]

Per ``generate(2, 1, seed, gain_levels="transition")``, Scenario 2, AoI cap 30: the optimum
and the greedy (``core.optimal``), the rollout teacher (``core.teacher.Teacher``, one slot of
greedy rollouts, 8 rollouts; the expert) and the pair actor distilled from it by DAgger
(``training.expert.clone`` with ``expert = "teacher"``: round 0 on the teacher's states, then
rounds on the actor's own), each evaluated exactly (the actor through its ``pack`` mapping).
"agree" columns: on 16 x 400 slots of the learner's own simulated states, the share where the
policy's allocation is the optimum's (its action table), for the greedy, the teacher and the
learner. One JSON line per seed, then a markdown table.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from core.env import RemoteEstimationVectorEnv, split_observation
from core.optimal import CappedMDP
from core.policies import make_policy, virtual_action_policy
from core.spec import generate
from training.common import set_torch_threads
from training.expert import clone, make_expert
from training.ppo import PPOConfig, make_actor


def same(a, b) -> np.ndarray:
    return (a.channel == b.channel).all(-1) & np.isclose(a.power, b.power).all(-1)


def row(seed: int, args) -> dict:
    t0 = time.perf_counter()
    spec = generate(args.sensors, 1, seed=seed, gain_levels="transition")
    cfg = PPOConfig.build(scenario=2, n_sensors=args.sensors, n_channels=1, mapping="pack",
                          actor="pairs", expert="teacher", teacher_rollout_slots=1,
                          bc_rounds=args.rounds, bc_grad_steps=args.grad_steps,
                          bc_priority_weight=100.0, seed=seed).finalize()
    torch.manual_seed(seed)
    actor = make_actor(cfg, spec)
    clone(actor, spec, cfg, seed=seed)

    def mean(aoi, csi):
        with torch.no_grad():
            return actor.mean(torch.from_numpy(aoi), torch.from_numpy(csi)).numpy()

    learner = virtual_action_policy(mean, spec, 2, "pack")
    mdp = CappedMDP(spec, 2, args.aoi_cap)
    opt = mdp.solve()
    greedy = make_policy("greedy", spec, 2, mdp.costs)
    teacher = make_expert(cfg, spec, mdp.costs)
    out = {"seed": seed, "optimal": opt.cost}
    for name, policy in (("greedy", greedy), ("teacher", teacher), ("learner", learner)):
        out[name] = mdp.evaluate(policy, v0=opt.value).cost
    best = mdp.table_policy(opt.policy)
    env = RemoteEstimationVectorEnv(spec, 2, num_envs=16, mapping="pack", episode_length=400)
    obs, _ = env.reset(seed=1000 + seed)
    agree = {"greedy": 0, "teacher": 0, "learner": 0}
    for _ in range(400):
        aoi, csi = split_observation(obs, args.sensors, 1)
        want = best(aoi, csi)
        for name, policy in (("greedy", greedy), ("teacher", teacher), ("learner", learner)):
            agree[name] += int(same(policy(aoi, csi), want).sum())
        obs, *_ = env.step_allocation(learner(aoi, csi))
    out |= {f"agree_{k}": v / (16 * 400) for k, v in agree.items()}
    out["seconds"] = round(time.perf_counter() - t0, 1)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    p.add_argument("--sensors", type=int, default=2)
    p.add_argument("--aoi-cap", type=int, default=30)
    p.add_argument("--rounds", type=int, default=6)
    p.add_argument("--grad-steps", type=int, default=600)
    args = p.parse_args()
    set_torch_threads(1)
    rows = []
    for seed in args.seeds:
        rows.append(row(seed, args))
        print(json.dumps(rows[-1]), flush=True)
    print("| system | optimum | greedy | teacher | learner | agree with the optimum: greedy "
          "/ teacher / learner | s |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        o = r["optimal"]
        print(f"| `generate({args.sensors}, 1, {r['seed']})` | {o:.3f} | {r['greedy'] / o:.4f} | "
              f"{r['teacher'] / o:.4f} | {r['learner'] / o:.4f} | {r['agree_greedy']:.3f} / "
              f"{r['agree_teacher']:.3f} / {r['agree_learner']:.3f} | {r['seconds']:.0f} |")


if __name__ == "__main__":
    main()

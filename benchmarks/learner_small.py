"""Expert iteration on small systems: optimum / greedy / teacher / learner, exact.

    python benchmarks/learner_small.py [--seeds 0 1 2 3 4] [--rounds 6] [--grad-steps 600]
        [--set FIELD=VALUE ...]
    python benchmarks/learner_small.py --generalist models/generalist-s2 [--sensors 3]
    python benchmarks/learner_small.py --pool 64 --no-teacher [--set next_slot_features=true]
    python benchmarks/learner_small.py --expert optimum --no-teacher --sensors 3 --aoi-cap 20

Per ``generate(2, 1, seed, gain_levels="transition")``, Scenario 2, AoI cap 30: the optimum
and the greedy (``core.optimal``), the rollout teacher (``core.teacher.Teacher``, one slot of
greedy rollouts, 8 rollouts; the expert) and the pair actor distilled from it by DAgger
(``training.expert.clone`` with ``expert = "teacher"``: round 0 on the teacher's states, then
rounds on the actor's own), each evaluated exactly (the actor through its ``pack`` mapping).
"agree" columns: on 16 x 400 slots of the learner's own simulated states, the share where the
policy's allocation is the optimum's (its action table), for the greedy, the teacher and the
learner. One JSON line per seed, then a markdown table.

``--expert optimum``: the learner distilled from the optimum's own action table instead of
the teacher (the greedy's urgencies explain its plans to the ``pack`` inverse): a perfect
teacher, so what is left is what the actor, its mapping and the cloning cannot reproduce.
With ``--pool``, each pooled training system's own optimum (never the evaluated systems').

``--generalist FOLDER``: the shipped generalist baked for each system (``core.bake``, no
training) instead of a learner distilled on it; the "learner" columns are then the baked
generalist's. ``--pool K``: one pair actor distilled from the teacher over K drawn systems of
the same size, pooled (``training.generalist.draw_system``'s start draws, transition
channels; ``training.expert.clone``), none of them the systems it is then evaluated on (a
generalist of small systems, without the export).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from core.bake import bake
from core.env import RemoteEstimationVectorEnv, split_observation
from core.optimal import CappedMDP
from core.policies import make_policy, virtual_action_policy
from core.spec import generate
from training.common import set_torch_threads
from training.evaluate import onnx_mean_fn, torch_mean_fn
from training.expert import Optimum, clone, make_expert
from training.generalist import BC_DRAWS, draw_system
from training.ppo import PPOConfig, make_actor
from training.recipes import parse_sets


def same(a, b) -> np.ndarray:
    return (a.channel == b.channel).all(-1) & np.isclose(a.power, b.power).all(-1)


def distilled(spec, cfg, seed: int, expert=None):
    """The pair actor cloned on ``spec`` (DAgger) from the teacher, or from ``expert``, as a
    policy."""
    torch.manual_seed(seed)
    actor = make_actor(cfg, spec)
    clone(actor, [spec], cfg, seed=seed, experts=None if expert is None else [expert])
    return virtual_action_policy(torch_mean_fn(actor), spec, 2, "pack")


def baked(spec, folder: str):
    """The generalist in ``folder`` baked for ``spec``, its ONNX session as a policy."""
    graph = (Path(folder) / "actor.onnx").read_bytes()
    mapping = json.loads((Path(folder) / "card.json").read_text())["mapping"]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "actor.onnx"
        path.write_bytes(bake(graph, spec, 2, mapping))
        return virtual_action_policy(onnx_mean_fn(path), spec, 2, mapping)


def pooled(args):
    """The pair actor distilled from the teacher over ``args.pool`` drawn (N, 1) transition
    systems, pooled; a function of a spec giving it as that system's policy."""
    cfg = learner_config(args, 0, generalist=True, sensors_range=(args.sensors,) * 2,
                         channels_range=(1, 1), families=("transition",),
                         bc_systems=args.pool)
    specs = [draw_system(cfg, BC_DRAWS + k) for k in range(args.pool)]
    experts = None
    if args.expert == "optimum":  # each training system's own optimum
        experts = [Optimum(CappedMDP(spec, 2, args.aoi_cap)) for spec in specs]
    torch.manual_seed(0)
    actor = make_actor(cfg, specs[0])
    clone(actor, specs, cfg, seed=0, experts=experts)

    def policy(spec):
        actor.load_system(spec)
        return virtual_action_policy(torch_mean_fn(actor), spec, 2, "pack")

    return policy


def learner_config(args, seed: int, **fields) -> PPOConfig:
    base = dict(scenario=2, n_sensors=args.sensors, n_channels=1, mapping="pack",
                actor="pairs", expert="teacher", teacher_rollout_slots=1,
                bc_rounds=args.rounds, bc_grad_steps=args.grad_steps,
                bc_priority_weight=100.0, seed=seed)
    return PPOConfig.build(**(base | fields | parse_sets(PPOConfig, args.set))).finalize()


def row(seed: int, args, pool=None) -> dict:
    t0 = time.perf_counter()
    spec = generate(args.sensors, 1, seed=seed, gain_levels="transition")
    cfg = learner_config(args, seed)
    mdp = CappedMDP(spec, 2, args.aoi_cap)
    opt = mdp.solve()
    if pool is not None:
        learner = pool(spec)
    elif args.generalist:
        learner = baked(spec, args.generalist)
    else:
        learner = distilled(spec, cfg, seed, Optimum(mdp, opt) if args.expert == "optimum"
                            else None)
    policies = {"greedy": make_policy("greedy", spec, 2, mdp.costs), "learner": learner}
    if args.teacher:
        policies["teacher"] = make_expert(cfg, spec, mdp.costs)
    out = {"seed": seed, "optimal": opt.cost}
    for name, policy in policies.items():
        out[name] = mdp.evaluate(policy, v0=opt.value).cost
    best = mdp.table_policy(opt.policy)
    env = RemoteEstimationVectorEnv(spec, 2, num_envs=16, mapping="pack", episode_length=400)
    obs, _ = env.reset(seed=1000 + seed)
    agree = dict.fromkeys(policies, 0)
    for _ in range(400):
        aoi, csi = split_observation(obs, args.sensors, 1)
        want = best(aoi, csi)
        for name, policy in policies.items():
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
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a field of the learner's PPOConfig (repeatable), e.g. "
                        "bc_lr_end=0.05")
    p.add_argument("--expert", choices=("teacher", "optimum"), default="teacher",
                   help="what the learner is distilled from: the teacher, or (a diagnostic of "
                        "what the actor and its mapping can reproduce) the exact optimum")
    p.add_argument("--teacher", action=argparse.BooleanOptionalAction, default=True,
                   help="the teacher's columns (its exact evaluation is the slow one at (3,1))")
    p.add_argument("--generalist", metavar="FOLDER",
                   help="evaluate this generalist baked for each system instead of a learner")
    p.add_argument("--pool", type=int, metavar="K",
                   help="evaluate one learner distilled over K other drawn systems pooled")
    args = p.parse_args()
    if args.pool is not None and (args.pool < 1 or args.generalist):
        p.error("--pool: K >= 1, and not with --generalist")
    if args.expert == "optimum" and args.generalist:
        p.error("--expert optimum: a learner distilled on each system or on a pool, not "
                "--generalist")
    set_torch_threads(1)
    pool = pooled(args) if args.pool else None
    rows = []
    for seed in args.seeds:
        rows.append(row(seed, args, pool))
        print(json.dumps(rows[-1]), flush=True)
    who = ("baked generalist" if args.generalist
           else f"learner pooled over {args.pool}" if args.pool else "learner")
    print(f"| system | optimum | greedy | teacher | {who} | agree with the optimum: greedy "
          f"/ teacher / {who} | s |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        o = r["optimal"]
        teacher = (f"{r['teacher'] / o:.4f}", f"{r['agree_teacher']:.3f}") if args.teacher \
            else ("-", "-")
        print(f"| `generate({args.sensors}, 1, {r['seed']})` | {o:.3f} | {r['greedy'] / o:.4f} | "
              f"{teacher[0]} | {r['learner'] / o:.4f} | {r['agree_greedy']:.3f} / "
              f"{teacher[1]} / {r['agree_learner']:.3f} | {r['seconds']:.0f} |")
    ratios = {k: [r[k] / r["optimal"] for r in rows] for k in ("greedy", "learner")}
    g, lr = ratios["greedy"], ratios["learner"]
    print(f"| mean / worst | | {np.mean(g):.4f} / {max(g):.4f} | | {np.mean(lr):.4f} / "
          f"{max(lr):.4f} | | |")


if __name__ == "__main__":
    main()

"""Which sensor the packing visits first, as a choice: its teacher, and a learner that
classifies it.

    python benchmarks/visit_first.py                       # (10,5), 8 rounds of 600 steps
    python benchmarks/visit_first.py --no-prior --hidden 128 --steps 1000 --scale 10

On ``generate(N, M, seed, gain_levels="transition")``, Scenario 2. Choice j is the greedy's
plan (``core.packing.plan``, full power, every channel) with sensor j's weight raised to
``2 max(w) + 1`` (visited first, the greedy's urgencies for the others), the move behind most
of the lookahead teacher's plans. The choice teacher takes, per state, the choice of least
exact expected next-slot cost. The learner is a pair network (``training.actors.PairActor``,
next-slot features) whose per-sensor priority outputs are the choice's logits (``--scale``
times them; with the prior, the greedy's log urgencies / 100 included, so that it starts at
the most urgent sensor), trained by DAgger (round 0 on the teacher's rollouts, then on its
own; 16 envs x 64 slots a round) on ``-log P(a best choice)`` (choices whose cost ties the
least are all right). Greedy, choice teacher and learner are then evaluated on the same
random numbers (``core.evaluate``, ``--slots`` x 4 runs, seed 12345).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.access import failure_of  # noqa: E402
from core.env import RemoteEstimationVectorEnv, split_observation  # noqa: E402
from core.evaluate import evaluate_policy  # noqa: E402
from core.mapping import Allocation  # noqa: E402
from core.packing import plan  # noqa: E402
from core.plant import CostTable  # noqa: E402
from core.policies import make_policy  # noqa: E402
from core.spec import generate  # noqa: E402
from training.actors import PairActor  # noqa: E402
from training.common import set_torch_threads  # noqa: E402


class Choices:
    """The N choices of a system: their plans, costs and the teacher's best set."""

    def __init__(self, spec):
        self.spec, self.n = spec, spec.n_sensors
        self.costs = CostTable(spec.plant_matrices())
        self.greedy = make_policy("greedy", spec, 2, self.costs)

    def plans(self, aoi, csi) -> tuple[np.ndarray, np.ndarray]:
        """channel, power (B, N choices, N sensors) of every choice."""
        w = self.greedy.urgency(aoi)
        cap = np.full(w.shape, self.spec.radio.p_max_w)
        channels, powers = [], []
        for j in range(self.n):
            raised = w.copy()
            raised[:, j] = 2 * w.max(-1) + 1
            c, p = plan(2, raised, csi, cap, self.spec.radio)
            channels.append(c)
            powers.append(np.where(c >= 0, p, 0.0))
        return np.stack(channels, 1), np.stack(powers, 1)

    def best(self, aoi, csi, plans=None) -> np.ndarray:
        """(B, N) bool: the choices of least one-slot cost (within rounding)."""
        channel, power = self.plans(aoi, csi) if plans is None else plans
        cost = np.stack([self.costs.expected_next(aoi, failure_of(
            2, csi, Allocation(channel[:, j], power[:, j]), self.spec.radio))
            for j in range(self.n)], 1)
        return cost <= cost.min(1, keepdims=True) * (1 + 1e-9) + 1e-12

    def allocation(self, aoi, csi, choice, plans=None) -> Allocation:
        """The plan of choice (B,) ints of each state (``plans``: :meth:`plans`, if known)."""
        channel, power = self.plans(aoi, csi) if plans is None else plans
        rows = np.arange(len(aoi))
        return Allocation(channel[rows, choice], power[rows, choice])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sensors", type=int, default=10)
    p.add_argument("--channels", type=int, default=5)
    p.add_argument("--seed", type=int, default=0, help="the system's generate() seed")
    p.add_argument("--rounds", type=int, default=8)
    p.add_argument("--steps", type=int, default=600, help="Adam steps a round (batch 128)")
    p.add_argument("--hidden", type=int, default=64)
    p.add_argument("--prior", action=argparse.BooleanOptionalAction, default=True,
                   help="logits include the greedy's order (the pack actor's prior)")
    p.add_argument("--scale", type=float, default=100.0, help="logits = scale x outputs")
    p.add_argument("--slots", type=int, default=2000)
    args = p.parse_args()
    set_torch_threads(1)
    n, m = args.sensors, args.channels
    spec = generate(n, m, seed=args.seed, gain_levels="transition")
    choices = Choices(spec)
    torch.manual_seed(0)
    net = PairActor(spec, 2, "pack", hidden=args.hidden, next_slot=True)
    net.priority_prior = args.prior
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)

    def logits(aoi, csi) -> torch.Tensor:
        mean, _ = net._raw(torch.as_tensor(aoi, dtype=torch.float32),
                           torch.as_tensor(csi, dtype=torch.float32))
        return args.scale * mean.reshape(len(aoi), n, m + 2)[..., 0]

    def learner(aoi, csi, slot=0) -> Allocation:
        with torch.no_grad():
            return choices.allocation(aoi, csi, logits(aoi, csi).argmax(-1).numpy())

    def teacher(aoi, csi, slot=0) -> Allocation:
        plans = choices.plans(aoi, csi)
        return choices.allocation(aoi, csi, choices.best(aoi, csi, plans).argmax(1), plans)

    data = {"aoi": [], "csi": [], "best": []}
    start = time.perf_counter()
    for r in range(args.rounds):
        env = RemoteEstimationVectorEnv(spec, 2, num_envs=16, mapping="pack",
                                        episode_length=None, seed=1000 * r + 1)
        obs, _ = env.reset()
        for _ in range(64):
            aoi, csi = split_observation(obs, n, m)
            plans = choices.plans(aoi, csi)
            best = choices.best(aoi, csi, plans)
            for key, value in (("aoi", aoi), ("csi", csi), ("best", best)):
                data[key].append(value)
            obs, *_ = env.step_allocation(choices.allocation(aoi, csi, best.argmax(1), plans)
                                          if r == 0 else learner(aoi, csi))
        x_aoi = torch.as_tensor(np.concatenate(data["aoi"]), dtype=torch.float32)
        x_csi = torch.as_tensor(np.concatenate(data["csi"]), dtype=torch.float32)
        y = torch.from_numpy(np.concatenate(data["best"]))
        losses, right = [], []
        for _ in range(args.steps):
            idx = torch.randint(0, len(y), (128,))
            lg, best = logits(x_aoi[idx], x_csi[idx]), y[idx]
            loss = -(torch.logsumexp(lg.masked_fill(~best, -torch.inf), -1)
                     - torch.logsumexp(lg, -1)).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
            right.append(best[torch.arange(len(idx)), lg.argmax(-1)].float().mean().item())
        print(f"round {r}: {len(y)} states, loss {np.mean(losses[-50:]):.3f}, a best choice "
              f"on {np.mean(right[-50:]):.3f} of the minibatches' states, "
              f"{time.perf_counter() - start:.0f} s", flush=True)

    print(f"\n| `generate({n}, {m}, {args.seed}, transition)`, S2 | avg sum MSE [95% CI] | "
          "/ greedy |\n|---|---|---|")
    greedy_mean = None
    for name, policy in (("greedy", choices.greedy), ("choice teacher", teacher),
                         ("choice learner", learner)):
        r = evaluate_policy(spec, 2, policy, slots=args.slots, seed=12345, num_envs=4,
                            mapping="pack")
        greedy_mean = r.mean if greedy_mean is None else greedy_mean
        print(f"| {name} | {r.mean:.3f} [{r.ci95[0]:.3f}, {r.ci95[1]:.3f}] | "
              f"{r.mean / greedy_mean:.4f} |", flush=True)


if __name__ == "__main__":
    main()

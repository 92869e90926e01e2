"""One actor for any system: PPO across generated systems (``PPOConfig.generalist``).

The "pairs" actor (``training.actors``) has no weight that depends on the system: the cost
table, the error rates and the gain normalisation reach it only through ``core.features``'
constants. So the same weights can be trained on a fresh system every update and then be
baked for any system without training (``core.bake``, ``python -m training.export
--generalist``).

Every system is drawn by :func:`draw_system` from the config's ranges (N, the sensor-to-channel
ratio, the channel family) with a seed that is a function of the run seed and a draw index, so a
resumed run draws the same systems: update ``u`` trains on draw ``u``, the expert start clones
draws ``BC_DRAWS + k`` and the periodic evaluation scores the held-out draws ``VAL_DRAWS + k``
(as the mean ratio to the greedy on the same random numbers).
"""

from __future__ import annotations

import numpy as np

from core.evaluate import evaluate_policy
from core.policies import make_policy
from core.spec import SystemSpec, generate
from training.expert import clone
from training.ppo import EVAL_SEED, PPO, PPOConfig
from training.runner import Run

BC_DRAWS, VAL_DRAWS = 10_000_000, 20_000_000  # draw indices of the start and validation systems
# Proposition 1's lambda on transition channels is computed on the product chain of the usable
# levels (4^M states) up to core.stability.MAX_STATES: at M = 9..11 one draw takes minutes.
TRANSITION_MAX_CHANNELS = 8
MAX_REDRAWS = 20


def draw_system(cfg: PPOConfig, index: int) -> SystemSpec:
    """The ``index``-th system of the run: N (``sensors_scale``), SCR, family from the config's
    ranges.

    A draw whose system cannot be made stabilisable (``core.spec.generate`` gives up) is
    redrawn, up to ``MAX_REDRAWS`` times.
    """
    for attempt in range(MAX_REDRAWS):
        seq = np.random.SeedSequence([cfg.seed, index, attempt])
        rng = np.random.default_rng(seq)
        family = str(rng.choice(cfg.draws.families))
        lo, hi = cfg.draws.sensors_range
        if cfg.draws.sensors_scale == "log":
            n = min(hi, int(np.exp(rng.uniform(np.log(lo), np.log(hi + 1)))))
        else:
            n = int(rng.integers(lo, hi + 1))
        top = cfg.draws.channels_range[1]
        if family == "transition":
            top = min(top, TRANSITION_MAX_CHANNELS)
        m = int(np.clip(round(n / rng.uniform(*cfg.draws.scr_range)),
                        cfg.draws.channels_range[0], top))
        try:
            return generate(n, m, seq.spawn(1)[0], gain_levels=family)
        except ValueError:
            continue
    raise ValueError(f"generalist: no stabilisable system in {MAX_REDRAWS} draws at index "
                     f"{index}; widen the ranges")


def reference_system(cfg: PPOConfig) -> SystemSpec:
    """The run's reference system (its ``system.json``): the first validation system."""
    return draw_system(cfg, VAL_DRAWS)


class Generalist(PPO):
    """PPO over drawn systems (see the module docstring); the same Algorithm as :class:`PPO`."""

    def __init__(self, cfg: PPOConfig, spec: SystemSpec, run: Run, progress: bool = False):
        self.val = [draw_system(cfg, VAL_DRAWS + k) for k in range(cfg.draws.val_systems)]
        self._greedy: dict = {}
        super().__init__(cfg, spec, run, progress)

    def _use_system(self, spec: SystemSpec) -> None:
        super()._use_system(spec)
        self.actor.load_system(spec)
        self.critic.load_system(spec)

    def _expert_start(self, run: Run, progress: bool) -> None:
        specs = [draw_system(self.cfg, BC_DRAWS + k) for k in range(self.cfg.draws.bc_systems)]
        clone(self.actor, specs, self.cfg, self.cfg.seed, run.deadline, run.log.write, progress)

    def update(self, update: int) -> dict:
        self._use_system(draw_system(self.cfg, update))
        return {**super().update(update), "n_sensors": self.n, "n_channels": self.m}

    def deterministic_eval(self, weights: dict | None = None, slots: int | None = None,
                           seed: int = EVAL_SEED) -> float:
        """Mean over the validation systems of the actor's average sum MSE / the greedy's."""
        cfg = self.cfg
        actor = self._actor_for(weights)
        slots = slots or cfg.selection.eval_slots
        ratios = []
        for k, spec in enumerate(self.val):
            actor.load_system(spec)
            key = (k, slots, seed)
            if key not in self._greedy:
                greedy = make_policy("greedy", spec, cfg.scenario)
                self._greedy[key] = evaluate_policy(
                    spec, cfg.scenario, greedy, slots=slots, seed=seed,
                    num_envs=cfg.selection.eval_envs).mean
            ratios.append(self._mse(actor, spec, slots, seed) / self._greedy[key])
        actor.load_system(self.spec)
        ratio = float(np.mean(ratios))
        return ratio if np.isfinite(ratio) else float("inf")

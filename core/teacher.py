"""A lookahead teacher for Scenarios 2 and 3: search around the greedy's plan, score each
candidate by its exact one-slot cost plus short Monte-Carlo rollouts of the greedy.

At (2,1) and (3,1) ``core.optimal`` shows that most of the greedy's gap to the optimum is in its
packing search (the exact one-slot best removes 59-86% of it) and that the greedy's expected
cost over one more slot as the value leaves <= 0.6%. Where the action set cannot be enumerated
(10 sensors on 5 channels: 21^10 actions), :class:`Teacher` searches a neighbourhood of the
greedy's plan instead, in two stages per slot:

1. **Candidates** (:meth:`Teacher.candidates`), one channel and power level per sensor, the
   greedy's own action set: the greedy's plan; that plan with each sensor dropped; with each
   sensor moved to (or added on) each (channel, level ``p_max / 2^k``, k < ``levels``); the
   OMA assignment at p_max (:func:`core.packing.assign`); the SIC packing
   (:func:`core.packing.pack`) with each sensor's weight raised above all others (visited
   first) and with it excluded (weight 0, the others repacked). At (10,5), 232 candidates.
2. **Scores**: every candidate's exact expected cost of the next slot
   (:meth:`core.plant.CostTable.expected_next` with the scenario decoder's exact failure
   probabilities, :func:`core.packing.plan_failure`); the ``keep`` best (the greedy's plan
   always among them) then get ``rollouts`` rollouts of ``rollout_slots`` slots of the greedy:
   sampled deliveries and channel steps, each rollout slot charged the greedy's exact expected
   next cost. The draws (delivery uniforms per sensor, channel uniforms per chain, stratified
   over the rollouts) are common to all candidates of a row (common random numbers), so their
   differences are not luck. The
   candidate of least total wins; ties go to the greedy's plan.

In ``core.optimal``'s terms the score is the lookahead on ``horizon_cost(greedy, H)`` with
``H = rollout_slots + 1``, estimated with ``rollouts`` samples, over the candidate set rather
than every action. ``rollout_slots = 0`` is the one-slot best over the candidates.

The teacher's own draws come from its ``seed`` (a generator it keeps), never from the
simulator's streams, so a run of the teacher and one of the greedy with the same simulator seed
see the same channel paths and decoding luck (:mod:`core.env`).
"""

from __future__ import annotations

import numpy as np

from core.access import decode, sample_delivery
from core.channel import MarkovChannels
from core.mapping import Allocation, best_choice, check_scenario, raised_first, single_channel
from core.packing import POWER_LEVELS, assign, pack, plan_failure
from core.plant import CostTable
from core.policies import make_policy


class Teacher:
    """The lookahead teacher (module docstring) as a policy ``(aoi, csi, slot) -> Allocation``.

    Parameters
    ----------
    spec : core.spec.SystemSpec
    scenario : 2 or 3
    rollout_slots : int >= 0
        Slots of the greedy rolled out after the candidate's slot (0: one-slot best).
    rollouts : int >= 1
        Rollouts per kept candidate (common to all candidates of a row).
    keep : int >= 1
        Candidates (the greedy's plan included) that the one-slot cost passes to the rollouts.
    levels : int >= 1
        Power levels ``p_max / 2^k``, k < levels, of the moved and repacked sensors.
    seed : seed of the rollouts' generator.
    costs : CostTable, optional (shared with the greedy).
    enumerate_up_to : int >= 0
        Where the greedy's action set (off, or one channel and level per sensor: (1 + M L)^N
        plans) has at most this many plans, the candidates are all of them, not the
        neighbourhood (0: never).
    """

    def __init__(self, spec, scenario: int, rollout_slots: int = 1, rollouts: int = 8,
                 keep: int = 8, levels: int = POWER_LEVELS, seed=0,
                 costs: CostTable | None = None, enumerate_up_to: int = 0):
        check_scenario(scenario)
        if scenario == 1:
            raise ValueError("scenario: the teacher searches SIC plans, scenarios 2 and 3 only")
        if rollout_slots < 0 or rollouts < 1 or keep < 1 or levels < 1 or enumerate_up_to < 0:
            raise ValueError(f"rollout_slots, enumerate_up_to >= 0, rollouts, keep, levels >= 1:"
                             f" got {rollout_slots}, {enumerate_up_to}, {rollouts}, {keep}, "
                             f"{levels}")
        self.scenario, self.radio = scenario, spec.radio
        self.n_sensors, self.n_channels = spec.n_sensors, spec.n_channels
        self.rollout_slots, self.rollouts, self.keep = rollout_slots, rollouts, keep
        self.costs = CostTable(spec.plant_matrices()) if costs is None else costs
        self.greedy = make_policy("greedy", spec, scenario, self.costs)
        self.channels = MarkovChannels(spec.transitions_array, spec.gain_levels_array)
        self.log_levels = np.log(spec.gain_levels_array)
        self.powers = spec.radio.p_max_w / 2.0 ** np.arange(levels)  # (L,) watts
        self.rng = np.random.default_rng(seed)
        self.every_plan = None  # (C, N) channel and power of every plan, where enumerated
        choices = 1 + self.n_channels * levels
        if choices ** self.n_sensors <= enumerate_up_to:
            pick = np.indices((choices,) * self.n_sensors).reshape(self.n_sensors, -1).T
            self.every_plan = (np.where(pick > 0, (pick - 1) // levels, -1),
                               np.where(pick > 0, self.powers[(pick - 1) % levels], 0.0))

    def urgency(self, aoi: np.ndarray) -> np.ndarray:
        """(B, N) the greedy's packing weights (what ``core.mapping.to_virtual`` orders by)."""
        return self.greedy.urgency(aoi)

    def candidates(self, aoi, csi, base: Allocation):
        """Candidate plans around the greedy's plan ``base`` (module docstring, stage 1).

        ``aoi`` (B, N) ints, ``csi`` (B, N, M) gains; ``base`` the greedy's allocation of them.
        Returns channel (B, C, N) ints (-1 = off) and power (B, C, N) watts, candidate 0 the
        greedy's plan; C = 1 + N + N M L + 1 + 2 N, or 1 + (1 + M L)^N where every plan is a
        candidate (``enumerate_up_to``).
        """
        b, n, m = csi.shape
        n_levels = len(self.powers)
        if self.scenario == 2:
            channel, power = base.channel, base.power
        else:  # the greedy sends on one channel per sensor: read it back from the matrix
            channel = np.where(base.power.max(-1) > 0, base.power.argmax(-1), -1)
            power = base.power.max(-1)
        if self.every_plan is not None:
            every_c, every_p = (np.broadcast_to(x, (b, *x.shape)) for x in self.every_plan)
            return (np.concatenate([channel[:, None], every_c], axis=1),
                    np.concatenate([power[:, None], every_p], axis=1))
        eye = np.eye(n, dtype=bool)
        # Drop sensor j: row j of the (N, N) block has entry j switched off.
        drop_c = np.where(eye, -1, channel[:, None, :])
        drop_p = np.where(eye, 0.0, power[:, None, :])
        # Move sensor j to channel c at level l: (N, M, L) rows with entry j replaced.
        at = eye[:, None, None, :]  # (N, 1, 1, N)
        move_c = np.where(at, np.arange(m)[None, :, None, None], channel[:, None, None, None, :])
        move_p = np.where(at, self.powers[None, None, :, None], power[:, None, None, None, :])
        move_c = np.broadcast_to(move_c, (b, n, m, n_levels, n)).reshape(b, -1, n)
        move_p = np.broadcast_to(move_p, (b, n, m, n_levels, n)).reshape(b, -1, n)
        weight = self.costs.weights(aoi)  # (B, N), the greedy's weights
        p_max = self.radio.p_max_w
        oma_c = assign(weight, csi, np.full(weight.shape, p_max), self.radio)
        oma_p = np.where(oma_c >= 0, p_max, 0.0)
        # Repacked: sensor j visited first (weight above every other's), or excluded.
        first = raised_first(weight, np.broadcast_to(np.arange(n), (b, n)))
        varied = np.concatenate([first, np.where(eye, 0.0, weight[:, None, :])],
                                axis=1)  # (B, 2N, N)
        tried = np.broadcast_to(self.powers, (b * 2 * n, n, n_levels))
        pack_c, pack_p = pack(varied.reshape(-1, n), np.repeat(csi, 2 * n, axis=0), tried,
                              self.radio)
        return (np.concatenate([channel[:, None], drop_c, move_c, oma_c[:, None],
                                pack_c.reshape(b, 2 * n, n)], axis=1),
                np.concatenate([power[:, None], drop_p, move_p, oma_p[:, None],
                                pack_p.reshape(b, 2 * n, n)], axis=1))

    def _allocation(self, channel, power, failure=None) -> Allocation:
        return single_channel(self.scenario, channel, power, self.n_channels, failure)

    def __call__(self, aoi, csi, slot=0) -> Allocation:
        aoi = np.asarray(aoi, dtype=np.int64)
        csi = np.asarray(csi, dtype=np.float64)
        b, n, m = csi.shape
        base = self.greedy(aoi, csi, slot)
        channel, power = self.candidates(aoi, csi, base)  # (B, C, N)
        c = channel.shape[1]
        failure = plan_failure(self.scenario, np.repeat(csi, c, axis=0), channel.reshape(-1, n),
                               power.reshape(-1, n), self.radio).reshape(b, c, n)
        first = self.costs.expected_next(aoi[:, None, :], failure)  # (B, C)
        # Copies of the greedy's plan are left out of the shortlist (they would take places).
        same = ((channel == channel[:, :1]) & (power == power[:, :1])).all(-1)
        same[:, 0] = False
        order = np.argsort(np.where(same, np.inf, first), axis=-1, kind="stable")
        others = order[order != 0].reshape(b, c - 1)[:, : self.keep - 1]
        kept = np.concatenate([np.zeros((b, 1), dtype=np.int64), others], axis=1)  # (B, K)
        rows = np.arange(b)[:, None]
        channel, power, failure = channel[rows, kept], power[rows, kept], failure[rows, kept]
        score = first[rows, kept] + self._rollout_cost(aoi, csi, channel, power)
        # First of the near-minima: the greedy's plan (candidate 0) unless another is better
        # beyond rounding.
        best = np.argmax(score <= score.min(-1, keepdims=True) * (1.0 + 1e-12), axis=-1)
        pick = np.arange(b)
        return self._allocation(channel[pick, best], power[pick, best], failure[pick, best])

    def _rollout_cost(self, aoi, csi, channel, power) -> np.ndarray:
        """(B, K) mean over rollouts of the greedy's expected costs in the ``rollout_slots``
        slots after each candidate plan ``channel``, ``power`` (B, K, N) of the state ``aoi``
        (B, N), ``csi`` (B, N, M); draws common to the K candidates of a row."""
        b, k, n = channel.shape
        r, m = self.rollouts, self.n_channels
        total = np.zeros((b, k))
        if self.rollout_slots == 0:
            return total
        level = np.abs(np.log(csi)[..., None] - self.log_levels).argmin(-1)  # (B, N, M)
        level = np.broadcast_to(level[:, None, None], (b, k, r, n, m))
        gains = np.broadcast_to(csi[:, None, None], (b, k, r, n, m))
        tau = np.broadcast_to(aoi[:, None, None], (b, k, r, n))
        allocation = self._allocation(np.repeat(channel[:, :, None], r, axis=2),
                                      np.repeat(power[:, :, None], r, axis=2))
        for step in range(self.rollout_slots):
            decoding = decode(self.scenario, gains.reshape(-1, n, m),
                              _flat(allocation, b * k * r), self.radio)
            u = np.broadcast_to(self._stratified((b, n)), (b, k, r, n)).reshape(-1, n)
            delivered = sample_delivery(decoding, u).reshape(b, k, r, n)
            tau = np.where(delivered, 1, tau + 1)
            v = np.broadcast_to(self._stratified((b, n, m)), level.shape)
            level = self.channels.step(level, v)
            gains = self.channels.gains(level)
            allocation = self.greedy(tau.reshape(-1, n), gains.reshape(-1, n, m), 0)
            cost = self.costs.expected_next(tau.reshape(-1, n), allocation.failure)
            total += cost.reshape(b, k, r).mean(-1)
        return total


    def _stratified(self, shape) -> np.ndarray:
        """(B, 1, R, ...) uniforms for ``shape`` = (B, ...): for every entry, one in each
        of the R strata [i/R, (i+1)/R), in random order (Latin hypercube). Each draw is still
        uniform, but the rollouts' mean has far less variance than with independent draws: at
        (2,1) 8 independent rollouts of one slot made the teacher worse than none."""
        r = self.rollouts
        strata = self.rng.permuted(np.broadcast_to(np.arange(r), (*shape, r)), axis=-1)
        u = (strata + self.rng.random((*shape, r))) / r
        return np.moveaxis(u, -1, 1)[:, None]


class ChoiceTeacher:
    """The best of the ``choice`` mapping's plans, every slot: the greedy's plan and the
    greedy's packing with each sensor visited first (:func:`core.mapping.best_choice`), by
    exact expected next-slot cost; a policy ``(aoi, csi, slot) -> Allocation`` (ties: the
    greedy's plan, then the lower sensor). It is the ``choice`` mapping with every sensor among
    its choices, and the expert its learners are cloned from (:meth:`label`)."""

    def __init__(self, spec, scenario: int, costs: CostTable | None = None):
        check_scenario(scenario, "choice")
        self.scenario, self.radio, self.n_sensors = scenario, spec.radio, spec.n_sensors
        self.costs = CostTable(spec.plant_matrices()) if costs is None else costs

    def urgency(self, aoi: np.ndarray) -> np.ndarray:
        """(B, N) the greedy's packing weights."""
        return self.costs.weights(aoi)

    def label(self, aoi, csi) -> tuple[Allocation, np.ndarray]:
        """The teacher's allocation of each state and (B, N) bool: the sensors whose
        visit-first plan has the least one-slot cost of the N (within rounding), the right
        answers of a ``choice`` learner."""
        aoi = np.asarray(aoi, dtype=np.int64)
        b, n = aoi.shape
        every = np.broadcast_to(np.arange(-1, n), (b, n + 1))  # the greedy's plan, then each
        kept, cost = best_choice(self.scenario, aoi, np.asarray(csi, dtype=np.float64),
                                 self.radio, self.costs, every)
        least = cost[:, 1:].min(-1, keepdims=True)
        return kept, cost[:, 1:] <= least * (1.0 + 1e-9) + 1e-12

    def __call__(self, aoi, csi, slot=0) -> Allocation:
        return self.label(aoi, csi)[0]


def _flat(allocation: Allocation, rows: int) -> Allocation:
    """``allocation`` with its batch axes flattened to ``rows``."""
    if allocation.channel is not None:  # scenario 2: (..., N) channel and power
        n = allocation.power.shape[-1]
        return Allocation(allocation.channel.reshape(rows, n), allocation.power.reshape(rows, n))
    return Allocation(None, allocation.power.reshape(rows, *allocation.power.shape[-2:]))

"""The exact optimum of a small system, and the exact cost of any policy on the same MDP.

The average-cost MDP of DESIGN, with the AoI capped at ``K`` slots:

- **State** ``(tau, levels)``: AoI ``tau_n`` in 1..K of every sensor (``tau' = 1`` after a
  delivery, else ``min(tau + 1, K)``) and the level index of every (sensor, channel) Markov
  chain. Index layout: ``V[g, t]`` with ``g`` the C-order ravel of the (N, M) levels over
  ``(H,) * (N M)`` (sensor-major) and ``t`` the ravel of ``tau - 1`` over ``(K,) * N``: G = H^(NM)
  channel states, T = K^N AoI states.
- **Cost** of a state: ``sum_n J_n(tau_n)`` (:class:`core.plant.CostTable`), the slot's cost
  before the decision. ``core.evaluate`` charges the next slot's cost instead: the same
  long-run average.
- **Actions**: Scenario 1 every assignment of exactly min(M, N) sensors to distinct channels
  (DESIGN); Scenarios 2 and 3 per sensor off or one (channel, power level ``p_max / 2^k``,
  k < ``levels``), the greedy's own set (``core.packing``), so (1 + M levels)^N actions. In
  Scenario 3 this is the action set the greedy uses (one channel per sensor), not every power
  split. The optimum is over that set: a policy sending at other powers (the paper's mappings,
  or ``pack`` with a power cap below p_max) is evaluated exactly all the same, and could cost
  less.
- **Decoding**: the exact joint law of the delivered set from ``core.access``. A chain delivers
  a prefix of its decoding order, and with one shared uniform per chain sensor n is delivered
  iff ``u >= f_n`` (its marginal failure probability, increasing along the chain), so
  ``P(exactly S) = max(0, min_{n in chain, not in S} f_n - max_{n in chain and S} f_n)`` per
  chain (min over nothing 1, max over nothing 0), times over the independent chains
  (:func:`core.access.delivery_law`). Outcome ``o`` in 0..2^N-1 delivers sensor n iff bit n
  of ``o`` is set.
- **Channels**: independent pairs, so ``E[V(tau', g') | g]`` is V contracted with each pair's
  transition matrix along that pair's axis (:meth:`CappedMDP.expect`).

:meth:`CappedMDP.solve` runs relative value iteration in the modified-policy-iteration form
(each minimisation over actions followed by ``eval_sweeps`` cheap sweeps of its policy), damped
``V <- (V + T V) / 2`` (aperiodicity) and normalised at the reference state (g = 0, tau = 1).
The average cost is bracketed by ``min`` and ``max`` of ``T V - V`` (Odoni's bounds, valid for
any V); it stops when they meet within ``tol`` (relative). :meth:`CappedMDP.evaluate` does the
same for a given policy (any ``core.policies``-style callable, time-periodic ones such as round
robin through a phase added to the state). Policies see the CSI as float32, as in the
simulator's observation; decoding uses the exact gains.

The cap: a policy that sees ``min(tau, K)``, evaluated on the MDP capped at ``K' > K``, costs
at least as much as on the one capped at K (the costs only rise), and the optimum at K' lies
between the optimum at K and the cost there of the K-optimal policy. :meth:`CappedMDP.raised`
measures that change (:func:`cap_change`); DESIGN's check is that it stays below 1e-4.

CLI::

    python -m core.optimal --system sys.json --scenario 2 [--levels 4] [--aoi-cap 30]
        [--model ID] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.access import decode, delivery_law, outcome_members
from core.mapping import Allocation, action_count, action_set, check_scenario
from core.packing import POWER_LEVELS
from core.plant import CostTable

#: Largest number of states (G T, times the period of a periodic policy) this module enumerates.
MAX_STATES = 20_000_000
#: Largest states x actions x outcomes of one minimisation sweep (its work grows with it: (3,1)
#: at K = 20 is 4.1e9, about 5 s a minimisation here).
MAX_WORK = 10_000_000_000
#: Largest outcome law of a given policy held in memory (states x outcomes, float64 entries).
MAX_LAW = 60_000_000
#: Relative change the raised cap may make (DESIGN: raising K changes the result by < 1e-4).
CAP_TOLERANCE = 1e-4
#: Array entries per chunk of channel states in a minimisation (memory of the temporaries).
CHUNK = 1 << 22
#: Weight of T V in a sweep, ``V <- (1 - a) V + a T V``: below 1 for aperiodicity (phases of a
#: periodic policy). At (2,1), 0.9 takes 31 sweeps to evaluate the greedy and 56 to solve, where
#: 0.5 takes 70 and 89.
DAMPING = 0.9


def capped_states(spec, aoi_cap: int) -> int:
    """K^N x H^(NM): the states of ``spec``'s MDP with AoI capped at ``aoi_cap``."""
    n, m = spec.n_sensors, spec.n_channels
    return aoi_cap**n * spec.n_levels ** (n * m)


def round_robin_period(n_sensors: int, n_channels: int) -> int:
    """Period in slots of ``core.policies`` round robin (min(M, N) sensors a slot, cyclic)."""
    return n_sensors // math.gcd(n_sensors, min(n_sensors, n_channels))


@dataclass(frozen=True)
class Solution:
    """The result of :meth:`CappedMDP.solve` or :meth:`CappedMDP.evaluate`.

    Attributes
    ----------
    cost : float
        Average sum cost per slot (midpoint of ``bounds``).
    bounds : (float, float)
        Odoni's bounds on it at the last sweep (relative width <= the solve's ``tol``).
    value : (P, G, T) float
        Relative value function (0 at phase 0, g = 0, tau = 1); P = 1 but for periodic policies.
    policy : (G, T) int or None
        The optimal action of each state, an index into :meth:`CappedMDP.actions`
        (``solve`` only).
    sweeps : int
        Bellman sweeps done (minimisations and policy sweeps together).
    seconds : float
        Wall time of the iteration (without building the policy's law).
    aoi_cap : int
        K of the MDP it was computed on.
    """

    cost: float
    bounds: tuple[float, float]
    value: np.ndarray
    policy: np.ndarray | None
    sweeps: int
    seconds: float
    aoi_cap: int


class _NullBar:
    """Progress bar that shows nothing (the interface of ``tqdm`` this module uses)."""

    def __init__(self, *args, **kwargs):
        pass

    def update(self, n=1):
        pass

    def set_postfix_str(self, s):
        pass

    def close(self):
        pass


def _check_stationary(law: np.ndarray) -> None:
    """``ValueError`` naming ``law`` unless it is a stationary policy's (period 1)."""
    if len(law) != 1:
        raise ValueError(f"law: a stationary policy's (period 1), got period {len(law)}")


class CappedMDP:
    """The MDP of a system and scenario with AoI capped at ``aoi_cap`` (module docstring).

    Parameters
    ----------
    spec : core.spec.SystemSpec
    scenario : 1, 2 or 3
    aoi_cap : int >= 2
        K, the largest AoI kept in the state.
    levels : int >= 1
        Scenarios 2, 3: power levels ``p_max / 2^k``, k < levels (the greedy's: 4).
    costs : CostTable, optional (shared with the policies to evaluate).

    Raises ``ValueError`` naming ``MAX_STATES`` when the system is too large to enumerate
    (and :meth:`action_laws` one naming ``MAX_WORK`` where it is too large to minimise over).
    """

    def __init__(self, spec, scenario: int, aoi_cap: int = 30, levels: int = POWER_LEVELS,
                 costs: CostTable | None = None):
        check_scenario(scenario)
        if aoi_cap < 2:
            raise ValueError(f"aoi_cap: must be >= 2, got {aoi_cap}")
        if levels < 1:
            raise ValueError(f"levels: must be >= 1, got {levels}")
        self.spec, self.scenario, self.aoi_cap, self.levels = spec, scenario, aoi_cap, levels
        n, m, h = spec.n_sensors, spec.n_channels, spec.n_levels
        self.n_sensors, self.n_channels, self.n_levels = n, m, h
        self.n_channel_states, self.n_aoi_states = h ** (n * m), aoi_cap**n
        self.n_outcomes = 2**n
        self.n_actions = action_count(scenario, n, m, levels)
        states = capped_states(spec, aoi_cap)
        if states > MAX_STATES:
            raise ValueError(
                f"system: too large to enumerate: K^N x H^(NM) = {aoi_cap}^{n} x {h}^{n * m} = "
                f"{states:,} states, above MAX_STATES = {MAX_STATES:,} (lower the AoI cap or "
                "use a smaller system)")
        self.costs = CostTable(spec.plant_matrices()) if costs is None else costs
        self.aoi_shape = (aoi_cap,) * n
        tau = np.stack(np.unravel_index(np.arange(self.n_aoi_states), self.aoi_shape), -1) + 1
        self.aoi = tau  # (T, N) ints in 1..K
        self.cost = self.costs(tau).sum(-1)  # (T,)
        grid = np.unravel_index(np.arange(self.n_channel_states), (h,) * (n * m))
        self.gains = spec.gain_levels_array[np.stack(grid, -1).reshape(-1, n, m)]  # (G, N, M)
        self.csi = self.gains.astype(np.float32).astype(np.float64)  # as policies observe it
        self.pair_transitions = spec.transitions_array.reshape(n * m, h, h)
        rows = max(1, CHUNK // (self.n_aoi_states * self.n_actions))
        self._chunks = [slice(i, i + rows) for i in range(0, self.n_channel_states, rows)]
        self._actions = None
        self._action_laws = None

    # ---- the model ------------------------------------------------------------------------

    def delivers(self, outcome) -> np.ndarray:
        """(..., N) bool: who outcome(s) ``outcome`` (bit masks) deliver."""
        return outcome_members(self.n_sensors)[np.asarray(outcome)]

    def actions(self) -> Allocation:
        """The action set as one Allocation with batch shape (A,) (module docstring)."""
        if self._actions is None:
            self._actions = action_set(self.scenario, self.n_sensors, self.n_channels,
                                       self.spec.radio.p_max_w, self.levels)
        return self._actions

    def outcome_law(self, gains: np.ndarray, allocation: Allocation) -> np.ndarray:
        """(B, 2^N) law of the delivered set of ``allocation`` (batch B) at ``gains`` (B, N, M)."""
        decoding = decode(self.scenario, gains, allocation, self.spec.radio)
        return delivery_law(decoding.failure(), decoding.chain)

    def action_laws(self) -> np.ndarray:
        """(G, A, 2^N) outcome law of every action in every channel state; raises
        ``ValueError`` naming ``MAX_WORK`` where minimising over the actions is too much work."""
        if self._action_laws is None:
            states = self.n_channel_states * self.n_aoi_states
            work = states * self.n_actions * self.n_outcomes
            if work > MAX_WORK:
                raise ValueError(
                    f"system: too large to enumerate: {states:,} states x {self.n_actions:,} "
                    f"actions x {self.n_outcomes} outcomes = {work:,}, above MAX_WORK = "
                    f"{MAX_WORK:,} (lower the AoI cap or the power levels, or use a smaller "
                    "system)")
            acts = self.actions()
            a, g = self.n_actions, self.n_channel_states
            out = np.empty((g, a, self.n_outcomes))
            for rows in self._chunks:
                gi = np.arange(g)[rows]
                every = acts[np.tile(np.arange(a), gi.size)]  # each action in each state
                gains = np.repeat(self.gains[gi], a, axis=0)
                out[rows] = self.outcome_law(gains, every).reshape(gi.size, a, -1)
            self._action_laws = out
        return self._action_laws

    def expect(self, v: np.ndarray) -> np.ndarray:
        """``E[v(tau, g') | g]`` for ``v`` (..., G, T): one contraction per (sensor, channel),
        pair i's axis being the middle one of ``(H^i, H, rest)`` (a batched matmul, no
        transposes)."""
        x, h = v, self.n_levels
        for i, p in enumerate(self.pair_transitions):
            x = np.matmul(p, x.reshape(*v.shape[:-2], h**i, h, -1))
        return x.reshape(v.shape)

    def after_values(self, value: np.ndarray):
        """``q(aoi, csi) -> (B, 2^N)``: for observations ``aoi`` (B, N), ``csi`` (B, N, M),
        ``E[value(tau'(o), g') | g]`` after each outcome o, of a relative value table ``value``
        (G, T) (:meth:`solve`'s, :meth:`evaluate`'s): the after-state values the ``value``
        mapping reads (``core.mapping.map_value``), exact."""
        expected = self.expect(value[None])[0]
        after = self.after_index()

        def q(aoi, csi) -> np.ndarray:
            g, t = self.state_index(aoi, csi)
            return expected[g[:, None], after[t]]
        return q

    def after_index(self) -> np.ndarray:
        """(T, 2^N) index of the AoI state after each outcome, from each AoI state."""
        tau = self.aoi[:, None, :]
        after = np.where(self.delivers(np.arange(self.n_outcomes)), 1,
                         np.minimum(tau + 1, self.aoi_cap)) - 1
        return np.ravel_multi_index(tuple(np.moveaxis(after, -1, 0)), self.aoi_shape)

    def stationary(self, law: np.ndarray, tol: float = 1e-12,
                   max_sweeps: int = 10_000) -> np.ndarray:
        """(G, T) long-run share of the slots in each state under the stationary policy of
        ``law`` (1, G, 2^N, T) (:meth:`policy_law`, :meth:`table_law`), by damped power
        iteration from the uniform law until a sweep moves less than ``tol`` of the mass."""
        _check_stationary(law)
        g, t = self.n_channel_states, self.n_aoi_states
        into = (np.arange(g)[:, None, None] * t + self.after_index().T[None]).reshape(-1)
        channel = self.expect(np.eye(g)[None])[0]  # (G, G'): P(g' | g)
        mass = np.full((g, t), 1.0 / (g * t))
        for _ in range(max_sweeps):
            moved = np.bincount(into, weights=(mass[:, None, :] * law[0]).reshape(-1),
                                minlength=g * t).reshape(g, t)
            new = (1.0 - DAMPING) * mass + DAMPING * (channel.T @ moved)
            if np.abs(new - mass).sum() <= tol:
                return new / new.sum()
            mass = new
        raise RuntimeError(f"max_sweeps: no convergence in {max_sweeps} sweeps")

    def state_index(self, aoi, csi) -> tuple[np.ndarray, np.ndarray]:
        """(g, t) indices (B,) of observations ``aoi`` (B, N) ints and ``csi`` (B, N, M) gains
        (the nearest gain level in log scale; AoI capped to 1..K)."""
        log_levels = np.log(self.spec.gain_levels_array)
        csi = np.asarray(csi, dtype=np.float64)
        level = np.abs(np.log(csi)[..., None] - log_levels).argmin(-1)
        g = np.ravel_multi_index(tuple(level.reshape(len(level), -1).T),
                                 (self.n_levels,) * (self.n_sensors * self.n_channels))
        tau = np.clip(np.asarray(aoi, dtype=np.int64), 1, self.aoi_cap) - 1
        return g, np.ravel_multi_index(tuple(tau.T), self.aoi_shape)

    # ---- iteration ------------------------------------------------------------------------

    def _successors(self, w) -> list[np.ndarray]:
        """``w`` (G, T) at the next AoI state of every outcome: 2^N arrays broadcastable to
        (G, K, ..., K), by slicing (a delivered sensor's axis is w at AoI 1, a failed one's is w
        shifted by one, capped at K) rather than gathering each outcome's (G, T)."""
        k = self.aoi_cap
        shift = np.minimum(np.arange(1, k + 1), k - 1)
        x = w.reshape(len(w), *self.aoi_shape)
        out = []
        for delivered in self.delivers(np.arange(self.n_outcomes)):
            y = x[(slice(None), *(slice(0, 1) if d else slice(None) for d in delivered))]
            for axis in np.flatnonzero(~delivered) + 1:
                y = np.take(y, shift, axis=axis)
            out.append(y)
        return out

    def _policy_backup(self, v, law_of):
        """``T_pi v`` (P, G, T) for the policy whose probability of outcome o in phase p is
        ``law_of(p, o)`` (G, T); the next phase is p + 1 mod P."""
        w = self.expect(v)
        out = np.empty_like(v)
        grid = (self.n_channel_states, *self.aoi_shape)
        term = np.empty(grid)
        phases = len(v)
        for p in range(phases):
            total = np.zeros(grid)
            for o, succ in enumerate(self._successors(w[(p + 1) % phases])):
                total += np.multiply(law_of(p, o).reshape(grid), succ, out=term)
            out[p] = total.reshape(v.shape[1:]) + self.cost
        return out

    def _min_backup(self, v):
        """``T v`` (G, T) and the minimising action (G, T) for ``v`` (G, T)."""
        laws = self.action_laws()
        succ = self._successors(self.expect(v))
        out = np.empty_like(v)
        best = np.empty(v.shape, dtype=np.int32)
        for rows in self._chunks:
            g = len(best[rows])
            after = np.stack([np.broadcast_to(x[rows], (g, *self.aoi_shape)).reshape(g, -1)
                              for x in succ], 1)  # (g, O, T)
            q = laws[rows] @ after  # (g, A, T)
            best[rows] = q.argmin(1)
            out[rows] = self.cost + np.take_along_axis(q, best[rows][:, None], 1)[:, 0]
        return out, best

    def improve(self, value: np.ndarray) -> np.ndarray:
        """(G, T) action table of the one-step lookahead on ``value`` (G, T),
        ``argmin_a E[V(next state) | state, a]``: a policy-iteration step when ``value`` is a
        policy's relative value function (:meth:`evaluate`), e.g. the greedy's."""
        return self._min_backup(value)[1]

    def _table_law(self, table, aoi_index=None):
        """``law_of`` for an action table (G, T'); ``aoi_index`` (T,) maps this MDP's AoI
        states to the table's (None: the same)."""
        laws = self.action_laws()
        acts = table if aoi_index is None else table[:, aoi_index]
        return lambda p, o: np.take_along_axis(laws[:, :, o], acts, 1)

    @staticmethod
    def _bounds(tv, v):
        diff = tv - v
        return float(diff.min()), float(diff.max())

    @staticmethod
    def _damped(v, tv):
        v = (1.0 - DAMPING) * v + DAMPING * tv
        return v - v.reshape(-1)[0]

    def solve(self, tol: float = 1e-7, eval_sweeps: int = 10, max_sweeps: int = 10_000,
              progress=_NullBar) -> Solution:
        """Optimal average cost, relative value function and policy (module docstring).

        ``tol``: relative width of the bounds to stop at; ``eval_sweeps``: policy sweeps after
        each minimisation; ``progress``: a ``tqdm``-like factory (one tick per minimisation).
        """
        start = time.perf_counter()
        v = np.zeros((1, self.n_channel_states, self.n_aoi_states))
        bar = progress(desc="optimum", unit="sweep")
        sweeps = 0
        try:
            while True:
                tv, table = self._min_backup(v[0])
                sweeps += 1
                lo, hi = self._bounds(tv, v[0])
                bar.update()
                bar.set_postfix_str(f"cost in [{lo:.6g}, {hi:.6g}]")
                if hi - lo <= tol * abs(hi + lo) / 2:
                    break
                if sweeps >= max_sweeps:
                    raise RuntimeError(f"max_sweeps: no convergence in {max_sweeps} sweeps")
                v = self._damped(v, tv[None])
                law_of = self._table_law(table)
                for _ in range(eval_sweeps):
                    v = self._damped(v, self._policy_backup(v, law_of))
                sweeps += eval_sweeps
        finally:
            bar.close()
        return Solution((lo + hi) / 2, (lo, hi), v, table, sweeps,
                        time.perf_counter() - start, self.aoi_cap)

    def _iterate(self, law_of, phases, tol, max_sweeps, progress, desc, v0=None) -> Solution:
        """Damped relative value iteration of a fixed policy from ``v0`` (P, G, T) or 0."""
        start = time.perf_counter()
        shape = (phases, self.n_channel_states, self.n_aoi_states)
        v = np.zeros(shape) if v0 is None else np.broadcast_to(v0, shape).copy()
        bar = progress(desc=desc, unit="sweep")
        try:
            for sweep in range(1, max_sweeps + 1):
                tv = self._policy_backup(v, law_of)
                lo, hi = self._bounds(tv, v)
                bar.update()
                bar.set_postfix_str(f"cost in [{lo:.6g}, {hi:.6g}]")
                if hi - lo <= tol * abs(hi + lo) / 2:
                    return Solution((lo + hi) / 2, (lo, hi), v, None, sweep,
                                    time.perf_counter() - start, self.aoi_cap)
                v = self._damped(v, tv)
        finally:
            bar.close()
        raise RuntimeError(f"max_sweeps: no convergence in {max_sweeps} sweeps")

    def check_law_size(self, period: int = 1) -> None:
        """Raise ``ValueError`` naming ``MAX_LAW`` or ``MAX_STATES`` if a policy of ``period``
        phases is too large to evaluate (:meth:`policy_law`)."""
        states = period * self.n_channel_states * self.n_aoi_states
        if states > MAX_STATES or states * self.n_outcomes > MAX_LAW:
            raise ValueError(f"system: a policy's law has {states * self.n_outcomes:,} entries "
                             f"over {states:,} states, above MAX_LAW = {MAX_LAW:,} (or "
                             f"MAX_STATES = {MAX_STATES:,}); lower the AoI cap")

    def policy_law(self, policy, period: int = 1, progress=_NullBar) -> np.ndarray:
        """(P, G, 2^N, T) outcome law of ``policy(aoi, csi, slot) -> Allocation`` in every
        state, phase p calling it with ``slot = p`` (P = ``period``)."""
        self.check_law_size(period)
        t = self.n_aoi_states
        out = np.empty((period, self.n_channel_states, self.n_outcomes, t))
        bar = progress(desc="policy", unit="state", total=period * self.n_channel_states * t)
        try:
            for p in range(period):
                for rows in self._chunks:
                    gi = np.arange(self.n_channel_states)[rows]
                    aoi = np.tile(self.aoi, (gi.size, 1))
                    csi = np.repeat(self.csi[gi], t, axis=0)
                    allocation = policy(aoi, csi, p)
                    law = self.outcome_law(np.repeat(self.gains[gi], t, axis=0), allocation)
                    out[p, rows] = law.reshape(gi.size, t, -1).transpose(0, 2, 1)
                    bar.update(gi.size * t)
        finally:
            bar.close()
        return out

    def evaluate(self, policy=None, period: int = 1, *, law=None, v0=None, tol: float = 1e-7,
                 max_sweeps: int = 10_000, progress=_NullBar) -> Solution:
        """Exact average cost of ``policy`` (a ``core.policies``-style callable; periodic in
        the slot with ``period``), or of a precomputed ``law`` (P, G, 2^N, T) of
        :meth:`policy_law`. ``v0`` (P or 1, G, T): a start for the iteration (e.g. the
        optimum's value function), changing only how many sweeps it takes."""
        if law is None:
            law = self.policy_law(policy, period, progress)
        return self._iterate(lambda p, o: law[p, :, o], len(law), tol, max_sweeps,
                             progress, "evaluate", v0)

    def horizon_cost(self, law: np.ndarray, horizon: int) -> np.ndarray:
        """(G, T) expected sum cost of the state and the next ``horizon - 1`` ones under the
        stationary policy of ``law`` (1, G, 2^N, T): ``T_pi^horizon 0``. :meth:`improve` on it
        is the lookahead over every action with the policy's ``horizon - 1``-slot rollouts
        (infinitely many) as the value; ``horizon = 1`` is the exact one-slot (myopic) best."""
        _check_stationary(law)
        v = np.zeros((1, self.n_channel_states, self.n_aoi_states))
        for _ in range(horizon):
            v = self._policy_backup(v, lambda p, o: law[p, :, o])
        return v[0]

    def table_law(self, table) -> np.ndarray:
        """(1, G, 2^N, T) outcome law of the stationary policy ``table`` (G, T) of action
        indices, as :meth:`policy_law` gives it."""
        laws = self.action_laws()[np.arange(self.n_channel_states)[:, None], table]  # (G, T, O)
        return laws.transpose(0, 2, 1)[None]

    def evaluate_table(self, table, tol: float = 1e-7, max_sweeps: int = 10_000,
                       progress=_NullBar) -> Solution:
        """Exact average cost of the stationary policy ``table`` (G, T) of action indices."""
        return self._iterate(self._table_law(table), 1, tol, max_sweeps, progress, "evaluate")

    # ---- the cap ----------------------------------------------------------------------------

    def raised(self, by: int = 10) -> CappedMDP:
        """The same MDP with the AoI capped at ``aoi_cap + by`` (shared cost table)."""
        return CappedMDP(self.spec, self.scenario, self.aoi_cap + by, self.levels, self.costs)

    def clip_index(self, other: CappedMDP) -> np.ndarray:
        """(T of ``other``,) index of each of its AoI states with AoI capped at this K."""
        tau = np.minimum(other.aoi, self.aoi_cap) - 1
        return np.ravel_multi_index(tuple(tau.T), self.aoi_shape)

    def table_policy(self, table):
        """The stationary policy of an action table (G, T) as ``policy(aoi, csi, slot)``
        (observations mapped by :meth:`state_index`), e.g. to simulate the optimum."""
        acts = self.actions()

        def policy(aoi, csi, slot=0) -> Allocation:
            return acts[table[self.state_index(aoi, csi)]]
        return policy


def cap_change(mdp: CappedMDP, result: Solution, *, law=None, by: int = 10,
               tol: float = 1e-7, progress=_NullBar) -> float:
    """Relative change of ``result`` when the AoI cap is raised by ``by``.

    The policy of ``result`` (its table for a solve, else ``law`` (P, G, 2^N, T), the law the
    evaluation used) is kept, seeing AoI capped at K, and evaluated on the MDP capped at
    K + ``by``: ``(cost there - result.cost) / result.cost``, >= 0 up to ``tol``. For a
    solve it bounds the change of the optimum itself (module docstring).
    """
    big = mdp.raised(by)
    clip = mdp.clip_index(big)
    big._action_laws = mdp._action_laws  # channel states and actions are the same
    if result.policy is not None:
        law_of = big._table_law(result.policy, clip)
        phases = 1
    else:
        law_of, phases = (lambda p, o: law[p, :, o][:, clip]), len(law)
    raised = big._iterate(law_of, phases, tol, 10_000, progress, f"K = {big.aoi_cap}",
                          result.value[..., clip])
    return (raised.cost - result.cost) / result.cost


# ---- a card's optimum -----------------------------------------------------------------------

#: AoI caps a card's optimum tries, largest first: the first whose MDP can be minimised over.
CARD_CAPS = (30, 20, 10)


def card_cap(spec, scenario: int, levels: int = POWER_LEVELS) -> int:
    """The largest of :data:`CARD_CAPS` at which ``spec`` can be solved (``ValueError``, naming
    the limit, if none)."""
    error = None
    for cap in CARD_CAPS:
        try:
            mdp = CappedMDP(spec, scenario, cap, levels)
        except ValueError as exc:
            error = exc
            continue
        work = mdp.n_channel_states * mdp.n_aoi_states * mdp.n_actions * mdp.n_outcomes
        if work <= MAX_WORK:
            return cap
        error = ValueError(f"system: too large to enumerate at AoI cap {cap}: {work:,} > "
                           f"MAX_WORK = {MAX_WORK:,}")
    raise error


def optimum_key(spec, scenario: int, aoi_cap: int, levels: int) -> str:
    """The key of a solve in an optimum cache (system hash, scenario, cap, levels)."""
    import hashlib
    digest = hashlib.sha256(spec.to_json().encode()).hexdigest()[:16]
    return f"{digest}|s{scenario}|k{aoi_cap}|l{levels}"


def card_optimum(spec, scenario: int, policy, *, levels: int = POWER_LEVELS,
                 aoi_cap: int | None = None, cache=None, tol: float = 1e-7,
                 progress=_NullBar) -> dict:
    """What a small system's card carries (``core.artifact.Optimum``): the exact optimum, the
    greedy's exact cost and ``policy``'s (an actor through its mapping), on the MDP capped at
    ``aoi_cap`` (default :func:`card_cap`). ``cache``: a JSON file of the solves (optimum and
    greedy, keyed by :func:`optimum_key`), read and extended, so that a (3,1) system is solved
    once; the policy is always evaluated afresh."""
    from core.files import atomic_write_bytes
    from core.policies import make_policy

    cap = card_cap(spec, scenario, levels) if aoi_cap is None else aoi_cap
    mdp = CappedMDP(spec, scenario, cap, levels)
    key = optimum_key(spec, scenario, cap, levels)
    store = json.loads(Path(cache).read_text()) if cache and Path(cache).exists() else {}
    solved = store.get(key)
    v0 = None
    if solved is None:
        opt = mdp.solve(tol=tol, progress=progress)
        greedy = mdp.evaluate(make_policy("greedy", spec, scenario, mdp.costs), v0=opt.value,
                              tol=tol, progress=progress)
        solved = {"optimal": opt.cost, "greedy": greedy.cost, "optimal_seconds":
                  round(opt.seconds, 1)}
        v0 = opt.value
        if cache:
            store[key] = solved
            Path(cache).parent.mkdir(parents=True, exist_ok=True)
            atomic_write_bytes(cache, (json.dumps(store, indent=1) + "\n").encode())
    start = time.perf_counter()
    actor = mdp.evaluate(policy, v0=v0, tol=tol, progress=progress).cost
    optimal, greedy = solved["optimal"], solved["greedy"]
    return {"aoi_cap": cap, "levels": levels, "optimal": optimal, "greedy": greedy,
            "actor": actor, "greedy_ratio": greedy / optimal, "actor_ratio": actor / optimal,
            "actor_seconds": round(time.perf_counter() - start, 1),
            "solver": "core.optimal (relative value iteration, exact)"}


# ---- CLI -------------------------------------------------------------------------------------


def _bar_factory(enabled: bool):
    """``tqdm`` on stderr where it is installed (the training and client extras) and wanted."""
    if not enabled:
        return _NullBar
    try:
        from tqdm import tqdm
    except ImportError:
        return _NullBar
    return lambda **kw: tqdm(file=sys.stderr, leave=False, **kw)


def _model_policy(model_id: str, models_dir: str, spec, scenario: int):
    """The policy of ``models_dir/model_id`` (``actor.onnx`` via onnxruntime, its card's
    mapping), checked against ``spec`` and ``scenario``."""
    from core.policies import virtual_action_policy

    folder = Path(models_dir) / model_id
    card = json.loads((folder / "card.json").read_text())
    if card.get("scenario") != scenario:
        raise ValueError(f"--model: {model_id} is for scenario {card.get('scenario')}, "
                         f"not --scenario {scenario}")
    if (card.get("n_sensors"), card.get("n_channels")) != (spec.n_sensors, spec.n_channels):
        raise ValueError(f"--model: {model_id} is for (N, M) = ({card.get('n_sensors')}, "
                         f"{card.get('n_channels')}), the system is ({spec.n_sensors}, "
                         f"{spec.n_channels})")
    import onnxruntime as ort  # only here: core's own dependencies are numpy and scipy

    session = ort.InferenceSession(str(folder / "actor.onnx"), providers=["CPUExecutionProvider"])

    def actor(aoi, csi):
        return session.run(["action"], {"aoi": aoi, "csi": csi})[0]
    return virtual_action_policy(actor, spec, scenario, card.get("mapping", "proposed"))


def run(spec, scenario: int, *, levels: int = POWER_LEVELS, aoi_cap: int = 30,
        raise_cap: int = 10, policies: dict | None = None, tol: float = 1e-7,
        progress=_NullBar) -> dict:
    """The optimum and the exact cost of the greedy (and of ``policies``, name -> stationary
    policy), with their cap checks, and ``lookahead``: the exact cost of one policy-iteration
    step from the greedy (:meth:`CappedMDP.improve` on its value function), what a lookahead
    teacher with a perfect critic reaches. The CLI's report as a dict."""
    from core.policies import make_policy

    mdp = CappedMDP(spec, scenario, aoi_cap, levels)
    mdp.check_law_size()  # before the solve, not after it
    report = {"scenario": scenario, "n_sensors": spec.n_sensors, "n_channels": spec.n_channels,
              "aoi_cap": aoi_cap, "levels": levels, "states": mdp.n_channel_states *
              mdp.n_aoi_states, "actions": mdp.n_actions}
    opt = mdp.solve(tol=tol, progress=progress)
    report |= {"optimal": opt.cost, "optimal_seconds": round(opt.seconds, 3)}
    checks = {}
    if raise_cap:
        checks["optimal"] = cap_change(mdp, opt, by=raise_cap, tol=tol, progress=progress)
    named = {"greedy": make_policy("greedy", spec, scenario, mdp.costs), **(policies or {})}
    for name, policy in named.items():
        start = time.perf_counter()
        law = mdp.policy_law(policy, progress=progress)
        result = mdp.evaluate(law=law, v0=opt.value, tol=tol, progress=progress)
        report[name] = result.cost
        report[f"{name}_ratio"] = result.cost / opt.cost
        report[f"{name}_seconds"] = round(time.perf_counter() - start, 3)
        if raise_cap:
            checks[name] = cap_change(mdp, result, law=law, by=raise_cap, tol=tol,
                                      progress=progress)
        if name == "greedy":
            # The teacher with a perfect critic: one policy-iteration step from the greedy.
            report["lookahead"] = mdp.evaluate_table(mdp.improve(result.value[0]), tol=tol,
                                                     progress=progress).cost
            report["lookahead_ratio"] = report["lookahead"] / opt.cost
    report["ratio"] = report["greedy_ratio"]
    if raise_cap:
        report["cap_check"] = {"raised_to": aoi_cap + raise_cap, "relative_change": checks,
                               "ok": bool(max(abs(c) for c in checks.values()) < CAP_TOLERANCE)}
    return report


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m core.optimal",
        description="The exact average-cost optimum of a small system (relative value "
                    "iteration, AoI capped at K), the greedy's exact cost on the same MDP and "
                    "their ratio.")
    p.add_argument("--system", required=True, help="system spec JSON (core.generate -o)")
    p.add_argument("--scenario", type=int, required=True, choices=(1, 2, 3))
    p.add_argument("--levels", type=int, default=POWER_LEVELS,
                   help=f"power levels p_max/2^k, k < LEVELS (default {POWER_LEVELS})")
    p.add_argument("--aoi-cap", type=int, default=30, help="K, the AoI cap (default 30)")
    p.add_argument("--raise-cap", type=int, default=10,
                   help="check the cap by re-evaluating at K + this (0: no check)")
    p.add_argument("--model", help="also the exact cost of models/ID/actor.onnx")
    p.add_argument("--models", default="models", help="models folder (default models)")
    p.add_argument("--tol", type=float, default=1e-7, help="relative width of the bounds")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; a user error exits with one ``error:`` line (:func:`core.cli.user_errors`)."""
    from core.cli import user_errors
    from core.spec import SystemSpec

    args = _parser().parse_args(argv)
    with user_errors(args.system):
        spec = SystemSpec.load(args.system)
        policies = ({args.model: _model_policy(args.model, args.models, spec, args.scenario)}
                    if args.model else None)
        report = run(spec, args.scenario, levels=args.levels, aoi_cap=args.aoi_cap,
                     raise_cap=args.raise_cap, policies=policies, tol=args.tol,
                     progress=_bar_factory(sys.stderr.isatty()))
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(f"system {args.system}: (N, M) = ({spec.n_sensors}, {spec.n_channels}), scenario "
          f"{args.scenario}, AoI cap {args.aoi_cap}, {report['states']:,} states, "
          f"{report['actions']} actions")
    print(f"optimal   {report['optimal']:.4f}  ({report['optimal_seconds']:.1f} s)")
    for name in ["greedy", "lookahead", *([args.model] if args.model else [])]:
        print(f"{name:9s} {report[name]:.4f}  ratio {report[f'{name}_ratio']:.4f}")
    if "cap_check" in report:
        check = report["cap_check"]
        worst = max(check["relative_change"].values(), key=abs)
        print(f"AoI cap {args.aoi_cap} -> {check['raised_to']}: largest relative change "
              f"{worst:.2e} ({'ok' if check['ok'] else 'ABOVE'} {CAP_TOLERANCE:g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

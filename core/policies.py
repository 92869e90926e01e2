"""Model-based baseline policies and lower bounds on the long-run average sum MSE.

A policy is a callable ``policy(aoi, csi, slot) -> Allocation`` on a batch: ``aoi`` (B, N)
ints, ``csi`` (B, N, M) power gains, ``slot`` an int or (B,) ints (only round robin uses it).
Every policy returns the real allocation format of its scenario (``channel`` + per-sensor
``power`` in scenarios 1, 2; a (B, N, M) ``power`` matrix in scenario 3).

- ``round_robin``: min(M, N) sensors in cyclic order, channels 0.. in that order, full power.
- ``greedy``: scenario 1 maximises the expected cost reduction
  ``(1 - eps_nm) (J_n(tau_n + 1) - J_n(1))`` over assignments (:func:`core.packing.assign`);
  scenarios 2 and 3 (:func:`core.packing.plan`) pack sensors onto channels, most urgent
  first, each onto the channel and power level (p_max / 2^k, k < 4) where it raises the
  expected cost reduction of that channel's SIC group the most, and only if it does; a slot
  takes the Scenario-1 assignment instead where that reduces the expected cost more.
- ``persistent``: the policy of the proof of Proposition 1: transmit the sensor with the
  largest AoI (ties: lower index) on its best channel at full power until it gets through.
  With AoI ties broken by index this is exactly "sensor 1 until success, then sensor 2, ...",
  and needs no state. In scenario 1 the other channels go to the next-oldest sensors (OMA, so
  this cannot hurt the target).
"""

from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

from core.mapping import Allocation, check_scenario, single_channel, to_allocation
from core import kernels
from core.packing import assign, plan_rows
from core.plant import CostTable

BASELINES = ("round_robin", "greedy", "persistent")
#: The policy name of a model's own exported actor, beside the baselines (the service's
#: ``?policy=`` and the client's ``--policy``).
ACTOR = "actor"
POLICIES = (ACTOR, *BASELINES)


class Policy(Protocol):
    def __call__(self, aoi: np.ndarray, csi: np.ndarray, slot) -> Allocation: ...


class _Baseline:
    def __init__(self, spec, scenario: int, costs: CostTable | None = None):
        check_scenario(scenario)
        self.scenario = scenario
        self.radio = spec.radio
        self.n_sensors, self.n_channels = spec.n_sensors, spec.n_channels
        self.costs = CostTable(spec.plant_matrices()) if costs is None else costs

    def urgency(self, aoi: np.ndarray) -> np.ndarray:
        """(B, N) cost avoided by a delivery now, J_n(tau_n + 1) - J_n(1), up to a positive
        factor per row that keeps it finite (:meth:`core.plant.CostTable.weights`)."""
        return self.costs.weights(aoi)

    def __call__(self, aoi, csi, slot=0) -> Allocation:
        aoi = np.asarray(aoi, dtype=np.int64)
        csi = np.asarray(csi, dtype=np.float64)
        channel = self.channels(aoi, csi, np.broadcast_to(np.asarray(slot), aoi.shape[:1]))
        power = np.where(channel >= 0, self.radio.p_max_w, 0.0)
        return single_channel(self.scenario, channel, power, self.n_channels)


class RoundRobin(_Baseline):
    def channels(self, aoi, csi, slot):
        k = min(self.n_channels, self.n_sensors)
        sensors = (slot[:, None] * k + np.arange(k)) % self.n_sensors  # (B, k)
        channel = np.full(aoi.shape, -1, dtype=np.int64)
        np.put_along_axis(channel, sensors, np.broadcast_to(np.arange(k), sensors.shape), -1)
        return channel


class Persistent(_Baseline):
    def channels(self, aoi, csi, slot):
        rows = np.arange(aoi.shape[0])
        order = np.argsort(-aoi, axis=-1, kind="stable")  # oldest first, ties: lower index
        target = order[:, 0]
        best = np.argmax(csi[rows, target], axis=-1)
        channel = np.full(aoi.shape, -1, dtype=np.int64)
        channel[rows, target] = best
        if self.scenario == 1:
            for b in rows:  # the free channels to the next-oldest sensors, in channel order
                free = [m for m in range(self.n_channels) if m != best[b]]
                others = order[b, 1 : 1 + len(free)]
                channel[b, others] = free[: len(others)]
        return channel


class Greedy(_Baseline):
    """Scenario 1: the best assignment. Scenarios 2 and 3: :func:`core.packing.plan` with the
    urgencies as weights at full power (SIC packing over power levels, or the Scenario-1
    assignment where that delivers more in the slot, so never worse than OMA per slot)."""

    def __call__(self, aoi, csi, slot=0) -> Allocation:
        aoi = np.asarray(aoi, dtype=np.int64)
        csi = np.asarray(csi, dtype=np.float64)
        gain = self.urgency(aoi)
        p_max = self.radio.p_max_w
        if self.scenario == 1:
            channel = assign(gain, csi, np.full(gain.shape, p_max), self.radio)
            return single_channel(1, channel, np.where(channel >= 0, p_max, 0.0), self.n_channels)
        # plan_rows on arrays made here in its types (plan's conversions and checks skipped)
        channel, power, failure, matrix = plan_rows(
            self.scenario, kernels.c_array(gain), kernels.c_array(csi), np.full(gain.shape, p_max),
            np.ones(csi.shape, dtype=bool), self.radio)
        if self.scenario == 2:
            return Allocation(channel, power, failure)
        return Allocation(None, matrix, failure)


_POLICIES = {"round_robin": RoundRobin, "greedy": Greedy, "persistent": Persistent}


def make_policy(name: str, spec, scenario: int, costs: CostTable | None = None) -> Policy:
    """A baseline policy by name (one of :data:`BASELINES`) for ``spec`` and ``scenario``."""
    if name not in _POLICIES:
        raise ValueError(f"policy: must be one of {BASELINES}, got {name!r}")
    return _POLICIES[name](spec, scenario, costs)


def virtual_action_policy(
    actor: Callable[[np.ndarray, np.ndarray], np.ndarray], spec, scenario: int,
    mapping: str = "proposed", costs: CostTable | None = None,
) -> Policy:
    """Wrap ``actor(aoi, csi) -> virtual action (B, D)`` (e.g. a trained mean) as a Policy.

    The actor gets float32 ``aoi`` (B, N) and ``csi`` (B, N, M), the exported actors' inputs.
    ``costs``: the system's cost table, which the ``choice`` mapping reads (built if None).
    """
    n, m, p_max = spec.n_sensors, spec.n_channels, spec.radio.p_max_w
    if mapping == "choice" and costs is None:
        costs = CostTable(spec.plant_matrices())

    def policy(aoi, csi, slot=0) -> Allocation:
        action = actor(np.asarray(aoi, dtype=np.float32), np.asarray(csi, dtype=np.float32))
        return to_allocation(scenario, action, n, m, p_max, mapping, csi=csi, radio=spec.radio,
                             aoi=np.asarray(aoi, dtype=np.int64), costs=costs)

    return policy


# ---- lower bounds ---------------------------------------------------------------------------


def _lower_hull(x: np.ndarray, y: np.ndarray) -> list[int]:
    """Indices of the lower convex hull of points sorted by increasing x (monotone chain)."""
    hull: list[int] = []
    for i in range(len(x)):
        while len(hull) >= 2:
            a, b = hull[-2], hull[-1]
            # drop b if it lies on or above the chord a -> i
            if (y[b] - y[a]) * (x[i] - x[a]) >= (y[i] - y[a]) * (x[b] - x[a]):
                hull.pop()
            else:
                break
        hull.append(i)
    return hull


def rate_relaxation_bound(costs: CostTable, n_channels: int, horizon: int = 2000) -> float:
    """Scenario 1 lower bound: at most M deliveries per slot.

    A sensor delivered on average every k slots costs at least the lower convex hull of
    ``(1/k, mean_{tau=1..k} J(tau))`` at its rate; minimise the sum over rates summing to at
    most M: a fractional knapsack over the hull segments, steepest first, every sensor starting
    at its longest period k_max <= ``horizon`` (shorter where the cost overflows). A policy
    that serves some sensor more rarely than that pays at least that sensor's
    ``mean_{tau <= k_max} J`` (the renewal cost ``sum_{tau <= L} J`` is convex in L), which
    must exceed the bound; otherwise ``ValueError`` (raise ``horizon``).
    """
    n = costs.n_sensors
    horizon = max(horizon, int(np.ceil(n / n_channels)) + 1)
    costs.extend(horizon)
    with np.errstate(over="ignore", invalid="ignore"):
        mean = np.cumsum(costs.table[:, 1 : horizon + 1], axis=1) / np.arange(1, horizon + 1)
    rate = 1.0 / np.arange(horizon, 0, -1)  # increasing rate = decreasing period k
    hulls, segments = [], []
    for s, c in enumerate(mean[:, ::-1]):
        finite = np.isfinite(c) & (c < 1e300)
        x, y = rate[finite], c[finite]
        hull = _lower_hull(x, y)
        hulls.append((x[hull], y[hull]))
        segments += [((y[a] - y[b]) / (x[b] - x[a]), x[b] - x[a], s) for a, b in zip(hull, hull[1:])]
    # Costs span hundreds of decades: choose the rates, then evaluate the hulls (no sums of
    # huge terms that cancel).
    rates = np.array([x[0] for x, _ in hulls])
    budget = n_channels - rates.sum()
    for _, width, s in sorted(segments, reverse=True):
        if budget <= 0:
            break
        take = min(width, budget)
        rates[s] += take
        budget -= take
    total = sum(float(np.interp(r, x, y)) for r, (x, y) in zip(rates, hulls))
    start_costs = [y[0] for _, y in hulls]
    if min(start_costs) < total:
        raise ValueError("horizon: too short for a valid rate-relaxation bound; raise it")
    return float(total)


def lower_bounds(spec, scenario: int, costs: CostTable | None = None) -> dict[str, float]:
    """Lower bounds on the long-run average sum MSE of any policy.

    ``floor``: sum_n J_n(1) (AoI is at least 1), every scenario. ``rate_relaxation``:
    scenario 1 only (NOMA can deliver more than M packets a slot).
    """
    check_scenario(scenario)
    costs = CostTable(spec.plant_matrices()) if costs is None else costs
    bounds = {"floor": costs.floor()}
    if scenario == 1:
        bounds["rate_relaxation"] = max(bounds["floor"], rate_relaxation_bound(costs, spec.n_channels))
    return bounds

"""Virtual action (the actor's continuous output) -> real allocation, batched.

The layout is sensor-major (DESIGN, "Action mapping"). ``clamp`` is to [-1, 1]. Every function
takes a leading batch shape ``...`` and returns an :class:`Allocation`.

| scenario          | virtual dims       | real action                                     |
|-------------------|--------------------|-------------------------------------------------|
| 1                 | N                  | top min(M, N) sensors -> channels 0..M-1, p_max |
| 2 (proposed)      | N (b+1), b=ceil(log2(M+1)) | b bits -> channel code, power p_max (a+1)/2 |
| 2 (naive)         | 2 N                | level floor((a+1)/2 (M+1)) -> channel, power    |
| 3                 | N (M+1)            | total power split over channels by weights      |
| 1, ``assign``     | N M                | score matrix -> best assignment (min(M, N) pairs) |
| 2, 3, ``pack``    | N (M+2)            | priority, power, channel scores -> SIC packing  |
| 2, 3, ``choice``  | N                  | which sensor the greedy's packing visits first  |
| 1, 2, 3, ``value``| 2^N                | the value after each delivered set -> best action |

The last four are the project's mappings beyond the paper. ``assign`` schedules the
assignment that maximises the sum of the clamped scores (``linear_sum_assignment``).
``pack`` reads per sensor ``[priority, power, s_1..s_M]``: weight
``exp(PRIORITY_SCALE clamp(priority))``, power cap ``p_max (clamp(power / POWER_REACH)+1)/2``
(so that a tanh mean reaches p_max) and allowed channels ``s_m > 0``, and plans with
:func:`core.packing.plan` (SIC packing by decreasing weight, each sensor where it raises its
group's weighted delivery the most, at one of the power levels cap/2^k, or the OMA assignment
if that delivers more); it needs the CSI and the radio. With priority = log urgency, full power
and every channel allowed it is exactly the Scenario-2/3 greedy.
``choice`` reads one score per sensor: the greedy's plan and the greedy's packing with each of
the ``CHOICES`` top-scored sensors visited first (:func:`best_choice`) are decoded exactly, and
the one of least expected next-slot cost is kept (the greedy's plan on ties), so it is never
worse than the greedy in the slot. It needs the AoI and the system's cost table besides the
CSI and the radio; a learner only has to rank, not to set weights to a precision the packing
resolves (``docs/results.md``).

``value`` reads the value (cost units) of the state after each outcome of the slot, outcome
``o`` delivering sensor n iff bit n of ``o`` is set, at the AoI it leads to and the CSI the
decision saw (an after-state critic, ``training.value``), and keeps the action of least
expected value over the whole action set the exact optimum is computed over
(:func:`action_set`, per sensor off or one (channel, power level); ties: the first), each
decoded exactly (:func:`core.access.delivery_law`): a one-step lookahead, for small systems
(at most ``VALUE_MAX_SENSORS`` sensors and ``VALUE_MAX_ACTIONS`` actions).

Every mapping but ``choice`` and ``value`` has an inverse, :func:`to_virtual`: a real
allocation -> a virtual action that maps back to that same allocation (for ``pack``, given the
weights that ordered it).
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import linear_sum_assignment

from core import kernels
from core.access import decode, delivery_law
from core.packing import POWER_LEVELS, plan_rows, power_matrix

SCENARIOS = (1, 2, 3)
MAPPINGS = ("proposed", "naive", "assign", "pack", "choice", "value")
MAPPING_SCENARIOS = {"proposed": (1, 2, 3), "naive": (2,), "assign": (1,), "pack": (2, 3),
                     "choice": (2, 3), "value": (1, 2, 3)}
PRIORITY_SCALE = 100.0  # pack: weight = exp(PRIORITY_SCALE * clamp(priority)), e^-100 .. e^100
POWER_REACH = 0.95  # pack: power = p_max unit(a / POWER_REACH), so a tanh mean reaches p_max
#: pack's inverse: margins (priority units, PRIORITY_SCALE x nats) tried first when it explains
#: a plan by one sensor visited first (:func:`_pack_virtual`)
RAISE_MARGINS = (0.05, 0.02)
CHOICES = 3  # choice: the top-scored sensors whose visit-first plans are decoded
VALUE_MAX_SENSORS = 10  # value: its actor outputs 2^N values
VALUE_MAX_ACTIONS = 1024  # value: the actions a decision decodes per state


@dataclass(frozen=True)
class Allocation:
    """A real resource allocation for a batch of slots.

    Attributes
    ----------
    channel : (..., N) int or None
        Channel of each sensor, -1 = not scheduled (scenarios 1 and 2); None in scenario 3.
    power : (..., N) or (..., N, M) float
        Transmit power in watts: per sensor (scenarios 1, 2), per sensor and channel (3).
    failure : (..., N) float or None
        Its exact failure probabilities (those of ``core.access.decode`` with the CSI it was
        planned for) where the mapping or policy computed them anyway (``pack``, the S2/S3
        greedy); None otherwise. Not part of the allocation's value: ignored by ``==``.
    """

    channel: np.ndarray | None
    power: np.ndarray
    failure: np.ndarray | None = field(default=None, compare=False, repr=False)

    def __getitem__(self, index) -> "Allocation":
        """The allocation of one batch element (or a slice of the batch)."""
        return Allocation(None if self.channel is None else self.channel[index], self.power[index],
                          None if self.failure is None else self.failure[index])


def channel_bits(n_channels: int) -> int:
    """b = ceil(log2(M + 1)) bits encode the M + 1 choices (no channel, channel 1..M)."""
    return max(1, math.ceil(math.log2(n_channels + 1)))


def virtual_dim(scenario: int, n_sensors: int, n_channels: int, mapping: str = "proposed") -> int:
    """Size D of the virtual action (the actor's mean output) for a scenario and mapping."""
    check_scenario(scenario, mapping)
    if mapping == "assign":
        return n_sensors * n_channels
    if mapping == "pack":
        return n_sensors * (n_channels + 2)
    if mapping == "value":
        check_value_size(scenario, n_sensors, n_channels)
        return 2**n_sensors
    if mapping == "choice" or scenario == 1:
        return n_sensors
    if scenario == 2:
        per_sensor = channel_bits(n_channels) + 1 if mapping == "proposed" else 2
        return n_sensors * per_sensor
    return n_sensors * (n_channels + 1)


def check_scenario(scenario: int, mapping: str = "proposed") -> None:
    if scenario not in SCENARIOS:
        raise ValueError(f"scenario: must be one of {SCENARIOS}, got {scenario!r}")
    if mapping not in MAPPINGS:
        raise ValueError(f"mapping: must be one of {MAPPINGS}, got {mapping!r}")
    if scenario not in MAPPING_SCENARIOS[mapping]:
        raise ValueError(f"mapping: {mapping!r} exists only for scenario(s) "
                         f"{MAPPING_SCENARIOS[mapping]}, got scenario {scenario}")


def check_value_size(scenario: int, n_sensors: int, n_channels: int) -> None:
    """ValueError naming the limit where the ``value`` mapping cannot serve a system."""
    if n_sensors > VALUE_MAX_SENSORS:
        raise ValueError(f"n_sensors: the 'value' mapping is for small systems: N = {n_sensors} "
                         f"> VALUE_MAX_SENSORS = {VALUE_MAX_SENSORS} (its actor outputs 2^N "
                         "values)")
    count = action_count(scenario, n_sensors, n_channels)
    if count > VALUE_MAX_ACTIONS:
        raise ValueError(f"n_channels: the 'value' mapping decodes every action a state, "
                         f"{count:,} at (N, M) = ({n_sensors}, {n_channels}), above "
                         f"VALUE_MAX_ACTIONS = {VALUE_MAX_ACTIONS:,}")


def action_count(scenario: int, n_sensors: int, n_channels: int,
                 levels: int = POWER_LEVELS) -> int:
    """Size of :func:`action_set`."""
    n, m = n_sensors, n_channels
    if scenario == 1:
        return math.comb(n, min(n, m)) * math.perm(m, min(n, m))
    return (1 + m * levels) ** n


@functools.lru_cache(maxsize=64)
def action_set(scenario: int, n_sensors: int, n_channels: int, p_max: float,
               levels: int = POWER_LEVELS) -> Allocation:
    """The small systems' action set, batch shape (A,): Scenario 1 every assignment of exactly
    min(M, N) sensors to distinct channels; Scenarios 2 and 3 per sensor off or one (channel,
    power ``p_max / 2^k``, k < ``levels``), the greedy's own set, so (1 + M levels)^N actions
    (sensor-major, the first sensor slowest; "off" first). Read-only arrays (cached)."""
    n, m = n_sensors, n_channels
    if scenario == 1:
        k = min(n, m)
        channel = np.array([c for c in itertools.product(range(-1, m), repeat=n)
                            if sum(x >= 0 for x in c) == k
                            and len({x for x in c if x >= 0}) == k], dtype=np.int64)
        out = single_channel(1, channel, np.where(channel >= 0, p_max, 0.0), m)
    else:
        choices = [(-1, 0.0)] + [(c, p_max / 2.0**j) for c in range(m) for j in range(levels)]
        combo = np.array(list(itertools.product(range(len(choices)), repeat=n)))  # (A, N)
        channel = np.array([c for c, _ in choices], dtype=np.int64)[combo]
        power = np.array([p for _, p in choices])[combo]
        out = single_channel(scenario, channel, power, m)
    for x in (out.channel, out.power):
        if x is not None:
            x.flags.writeable = False
    return out


def _unit(a: np.ndarray) -> np.ndarray:
    """(clamp(a) + 1) / 2, in [0, 1]."""
    return (np.clip(a, -1.0, 1.0) + 1.0) / 2.0


def _per_sensor(action, n_sensors: int, width: int) -> np.ndarray:
    action = np.asarray(action, dtype=np.float64)
    if action.shape[-1:] != (n_sensors * width,):
        raise ValueError(f"action: expected last dim {n_sensors * width}, got {action.shape}")
    return action.reshape(*action.shape[:-1], n_sensors, width)


def map_oma(action, n_channels: int, p_max: float) -> Allocation:
    """Scenario 1: sort descending (ties: lower index); the top min(M, N) get channels 0..M-1."""
    action = np.asarray(action, dtype=np.float64)
    channel = kernels.map_oma(kernels.c_array(action.reshape(-1, action.shape[-1])),
                              n_channels).reshape(action.shape)
    return Allocation(channel, np.where(channel >= 0, p_max, 0.0))


def map_sic_proposed(action, n_sensors: int, n_channels: int, p_max: float) -> Allocation:
    """Scenario 2, proposed binary mapping: b bits (most significant first) + a power entry."""
    b = channel_bits(n_channels)
    a = _per_sensor(action, n_sensors, b + 1)
    weights = 1 << np.arange(b - 1, -1, -1)
    code = ((a[..., :b] > 0) * weights).sum(-1)
    channel = np.where((code >= 1) & (code <= n_channels), code - 1, -1).astype(np.int64)
    power = np.where(channel >= 0, p_max * _unit(a[..., b]), 0.0)
    return Allocation(channel, power)


def map_sic_naive(action, n_sensors: int, n_channels: int, p_max: float) -> Allocation:
    """Scenario 2, naive benchmark: one entry quantised linearly to M + 1 levels + a power entry."""
    a = _per_sensor(action, n_sensors, 2)
    level = np.minimum(n_channels, np.floor(_unit(a[..., 0]) * (n_channels + 1))).astype(np.int64)
    channel = level - 1  # level 0 -> -1 (no channel)
    power = np.where(channel >= 0, p_max * _unit(a[..., 1]), 0.0)
    return Allocation(channel, power)


def map_irc(action, n_sensors: int, n_channels: int, p_max: float) -> Allocation:
    """Scenario 3: total ``p_max (a_{M+1}+1)/2`` split in proportion to ``(a_m + 1)/2``."""
    a = _per_sensor(action, n_sensors, n_channels + 1)
    weights = _unit(a[..., :n_channels])
    total = weights.sum(-1, keepdims=True)
    share = np.divide(weights, total, out=np.zeros_like(weights), where=total > 0)
    return Allocation(None, share * (p_max * _unit(a[..., n_channels]))[..., None])


def map_assign(action, n_sensors: int, n_channels: int, p_max: float) -> Allocation:
    """Scenario 1, ``assign``: the min(M, N) (sensor, channel) pairs of largest total score."""
    score = np.clip(_per_sensor(action, n_sensors, n_channels), -1.0, 1.0)
    flat = score.reshape(-1, n_sensors, n_channels)
    channel = np.full(flat.shape[:2], -1, dtype=np.int64)
    for row, s in zip(channel, flat):
        sensors, channels = linear_sum_assignment(s, maximize=True)
        row[sensors] = channels
    channel = channel.reshape(score.shape[:-1])
    return Allocation(channel, np.where(channel >= 0, p_max, 0.0))


def single_channel(scenario: int, channel, power, n_channels: int, failure=None) -> Allocation:
    """One channel per sensor (``channel`` (..., N), ``power`` (..., N) watts) as an allocation
    of ``scenario``: unchanged in scenarios 1, 2; a (..., N, M) power matrix in scenario 3.
    ``failure``: its exact failure probabilities (..., N), where known."""
    channel, power = np.asarray(channel), np.asarray(power, dtype=np.float64)
    if scenario in (1, 2):
        return Allocation(channel, np.where(channel >= 0, power, 0.0), failure)
    return Allocation(None, power_matrix(channel, power, n_channels), failure)


def map_pack(action, scenario: int, n_sensors: int, n_channels: int, csi, radio) -> Allocation:
    """Scenarios 2, 3, ``pack``: per sensor [priority, power, channel scores] -> SIC packing."""
    if csi is None or radio is None:
        raise ValueError("csi: the 'pack' mapping needs the CSI and the radio")
    a = _per_sensor(action, n_sensors, n_channels + 2)
    batch = a.shape[:-2]
    a = a.reshape(-1, n_sensors, n_channels + 2)
    csi = np.asarray(csi, dtype=np.float64)
    if csi.shape != (*batch, n_sensors, n_channels):
        csi = np.broadcast_to(csi, (*batch, n_sensors, n_channels))
    csi = kernels.c_array(csi.reshape(-1, n_sensors, n_channels))
    # np.clip's bits (NaN and -0.0 included) by two ufuncs, without its wrapper's overhead
    weight = np.exp(PRIORITY_SCALE * np.minimum(np.maximum(a[..., 0], -1.0), 1.0))
    cap = radio.p_max_w * ((np.minimum(np.maximum(a[..., 1] / POWER_REACH, -1.0), 1.0) + 1.0)
                           / 2.0)
    channel, power, failure, matrix = plan_rows(scenario, weight, csi, cap,
                                                np.ascontiguousarray(a[..., 2:] > 0), radio)
    shape = (*batch, n_sensors)
    if scenario == 2:  # plan_rows' power is already 0 where no channel
        return Allocation(channel.reshape(shape), power.reshape(shape), failure.reshape(shape))
    return Allocation(None, matrix.reshape(*shape, n_channels), failure.reshape(shape))


def raised_first(weight, sensors) -> np.ndarray:
    """(..., C, N) ``weight`` (..., N) with sensor ``sensors[..., c]`` raised to ``2 max(w) + 1``
    in row c (-1: none raised): the packing visits it first, the others in their order
    (``core.teacher``'s repack with one sensor first)."""
    weight = np.asarray(weight, dtype=np.float64)
    sensors = np.asarray(sensors, dtype=np.int64)
    batch, (n, c) = np.broadcast_shapes(weight.shape[:-1], sensors.shape[:-1]), \
        (weight.shape[-1], sensors.shape[-1])
    raised = kernels.raised_rows(
        kernels.c_array(np.broadcast_to(weight, (*batch, n)).reshape(-1, n)),
        kernels.c_array(np.broadcast_to(sensors, (*batch, c)).reshape(-1, c), np.int64))
    return raised.reshape(*batch, c, n)


def visit_first_plans(scenario: int, aoi, csi, radio, costs, sensors):
    """The greedy's plans (``core.packing.plan``, full power, every channel) with sensor
    ``sensors[b, c]`` visited first (:func:`raised_first`; -1: the greedy's own plan, the
    weights unchanged). ``aoi`` (B, N) ints, ``csi`` (B, N, M), ``sensors`` (B, C) ints,
    ``costs`` the system's ``core.plant.CostTable``. Returns channel, power, failure (B C, N)
    and, in scenario 3, the power matrices (B C, N, M) (else (B C, N, 0)), row ``b C + c``
    the plan of ``sensors[b, c]``."""
    sensors = kernels.c_array(sensors, np.int64)
    b, c = sensors.shape
    n = csi.shape[-2]
    raised = kernels.raised_rows(kernels.c_array(costs.weights(aoi)), sensors)
    rows = np.repeat(kernels.c_array(csi), c, axis=0)
    return plan_rows(scenario, raised.reshape(b * c, n), rows,
                     np.full((b * c, n), radio.p_max_w), np.ones(rows.shape, dtype=bool), radio)


def best_choice(scenario: int, aoi, csi, radio, costs, sensors):
    """Of :func:`visit_first_plans`, the one of least expected next-slot cost per state (ties:
    the earlier column). Returns the kept allocation (B, ...), with its exact failure
    probabilities, and every candidate's cost (B, C)."""
    channel, power, failure, matrix = visit_first_plans(scenario, aoi, csi, radio, costs,
                                                        sensors)
    aoi = kernels.c_array(aoi, np.int64)
    costs.reserve(int(aoi.max(initial=0)) + 1)
    cost, channel, power, failure, matrix = kernels.keep_least(costs.table, aoi, channel,
                                                                power, failure, matrix)
    if scenario == 2:
        return Allocation(channel, power, failure), cost
    return Allocation(None, matrix, failure), cost


def map_choice(action, scenario: int, n_sensors: int, n_channels: int, csi, radio, aoi,
               costs, choices: int = CHOICES) -> Allocation:
    """Scenarios 2, 3, ``choice``: of the greedy's plan and the visit-first plans of the
    ``choices`` sensors of highest score (ties: lower index), the one of least expected
    next-slot cost (:func:`best_choice`; ties: the greedy's plan first). ``aoi`` (..., N)
    ints, ``costs`` a ``core.plant.CostTable`` of the system."""
    for name, value in (("csi", csi), ("radio", radio), ("aoi", aoi), ("costs", costs)):
        if value is None:
            raise ValueError(f"{name}: the 'choice' mapping needs the CSI, the radio, the AoI "
                             "and the cost table")
    score = np.asarray(action, dtype=np.float64)
    if score.shape[-1:] != (n_sensors,):
        raise ValueError(f"action: expected last dim {n_sensors}, got {score.shape}")
    batch = score.shape[:-1]
    aoi, csi = (np.asarray(x, dtype=t) for x, t in ((aoi, np.int64), (csi, np.float64)))
    if aoi.shape != score.shape:
        aoi = np.broadcast_to(aoi, score.shape)
    if csi.shape != (*batch, n_sensors, n_channels):
        csi = np.broadcast_to(csi, (*batch, n_sensors, n_channels))
    rows = (-1, n_sensors)
    kept, _ = best_choice(scenario, aoi.reshape(rows), csi.reshape(*rows, n_channels), radio,
                          costs, kernels.top_choices(kernels.c_array(score.reshape(rows)),
                                                     min(choices, n_sensors)))
    shape = (*batch, n_sensors)
    channel = None if kept.channel is None else kept.channel.reshape(shape)
    return Allocation(channel, kept.power.reshape(*shape, *kept.power.shape[2:]),
                      kept.failure.reshape(shape))


def map_value(action, scenario: int, n_sensors: int, n_channels: int, csi, radio
              ) -> Allocation:
    """Any scenario, ``value``: ``action`` (..., 2^N) the value after each outcome (module
    docstring); of :func:`action_set`, the action of least ``sum_o P(o | csi, a) action[o]``
    (ties: the first), with its exact failure probabilities. ``csi`` (..., N, M)."""
    if csi is None or radio is None:
        raise ValueError("csi: the 'value' mapping needs the CSI and the radio")
    check_value_size(scenario, n_sensors, n_channels)
    q = np.asarray(action, dtype=np.float64)
    if q.shape[-1:] != (2**n_sensors,):
        raise ValueError(f"action: expected last dim {2**n_sensors}, got {q.shape}")
    batch, n, m = q.shape[:-1], n_sensors, n_channels
    q = q.reshape(-1, 2**n)
    csi = np.broadcast_to(np.asarray(csi, dtype=np.float64), (*batch, n, m)).reshape(-1, n, m)
    acts = action_set(scenario, n, m, float(radio.p_max_w))
    a, b = len(acts.power), len(q)
    # The laws depend on the CSI alone: each distinct CSI row is decoded once (an exact
    # evaluation asks for every AoI state at each channel state).
    if b == 1:  # np.unique's row sort would cost more than it saves
        unique, inverse = csi, np.zeros(1, dtype=np.int64)
    else:
        unique, inverse = np.unique(csi.reshape(b, -1), axis=0, return_inverse=True)
    u = len(unique)
    every = acts[np.tile(np.arange(a), u)]
    decoding = decode(scenario, np.repeat(unique.reshape(u, n, m), a, axis=0), every, radio)
    failure = decoding.failure()  # (U A, N)
    law = delivery_law(failure, decoding.chain).reshape(u, a, -1)
    inverse = inverse.reshape(-1)
    pick = np.einsum("bao,bo->ba", law[inverse], q).argmin(1)
    kept, rows = acts[pick], inverse * a + pick
    return Allocation(None if kept.channel is None else kept.channel.reshape(*batch, n),
                      kept.power.reshape(*batch, *kept.power.shape[1:]),
                      failure[rows].reshape(*batch, n))


def to_allocation(
    scenario: int, action, n_sensors: int, n_channels: int, p_max: float, mapping: str = "proposed",
    *, csi=None, radio=None, aoi=None, costs=None,
) -> Allocation:
    """Dispatch to the mapping of ``scenario`` and ``mapping``; ``pack`` also needs ``csi``
    (..., N, M) and ``radio`` (a core.spec.Radio), ``choice`` those and ``aoi`` (..., N) and
    ``costs`` (the system's ``core.plant.CostTable``), ``value`` the CSI and the radio."""
    check_scenario(scenario, mapping)
    if mapping == "assign":
        return map_assign(action, n_sensors, n_channels, p_max)
    if mapping == "pack":
        return map_pack(action, scenario, n_sensors, n_channels, csi, radio)
    if mapping == "choice":
        return map_choice(action, scenario, n_sensors, n_channels, csi, radio, aoi, costs)
    if mapping == "value":
        return map_value(action, scenario, n_sensors, n_channels, csi, radio)
    if scenario == 1:
        action = np.asarray(action, dtype=np.float64)
        if action.shape[-1:] != (n_sensors,):
            raise ValueError(f"action: expected last dim {n_sensors}, got {action.shape}")
        return map_oma(action, n_channels, p_max)
    if scenario == 2:
        fn = map_sic_proposed if mapping == "proposed" else map_sic_naive
        return fn(action, n_sensors, n_channels, p_max)
    return map_irc(action, n_sensors, n_channels, p_max)


# ---- inverses: real allocation -> a virtual action that maps back to it -------------------


def _signed(x) -> np.ndarray:
    """[0, 1] -> [-1, 1], the inverse of :func:`_unit` on its range."""
    return 2.0 * np.asarray(x, dtype=np.float64) - 1.0


def _not_in_image(mapping: str, why: str):
    return ValueError(f"allocation: not in the image of the {mapping!r} mapping ({why})")


def to_virtual(scenario: int, allocation: Allocation, n_sensors: int, n_channels: int,
               p_max: float, mapping: str = "proposed", *, weight=None, csi=None,
               radio=None) -> np.ndarray:
    """The inverse of :func:`to_allocation`: a virtual action (..., D) that maps to ``allocation``.

    Raises ``ValueError`` for an allocation the mapping cannot produce (e.g. Scenario 1 with
    fewer than min(M, N) sensors scheduled, or, for the paper's sort mapping, channels that
    are not 0..min(M, N)-1). ``pack`` needs ``weight`` (..., N) > 0, the weights that ordered
    the plan (e.g. the greedy's urgencies), and ``csi`` and ``radio``: it returns the least
    restrictive action that maps back (every channel allowed at full power, where the plan then
    reproduces the row, as for every greedy allocation; else the scheduled channel only, at
    the allocation's power), full power as 1 (a margin above ``POWER_REACH``). The round trip
    holds for allocations the plan can make with that mask and cap (e.g. every greedy and
    persistent allocation, and at (2,1)-(10,5) 99.6-100% of ``core.teacher``'s).
    """
    check_scenario(scenario, mapping)
    if mapping == "choice":
        raise ValueError("mapping: 'choice' has no inverse (which plan it keeps depends on the "
                         "AoI's costs); its learners are cloned on the best choices "
                         "(training.expert)")
    if mapping == "value":
        raise ValueError("mapping: 'value' has no inverse (its action is a value per outcome, "
                         "learned by training.value, not regressed)")
    n, m, k = n_sensors, n_channels, min(n_sensors, n_channels)
    channel = None if allocation.channel is None else np.asarray(allocation.channel)
    power = np.asarray(allocation.power, dtype=np.float64)
    if scenario == 1:
        if ((channel >= 0).sum(-1) != k).any():
            raise _not_in_image(mapping, f"Scenario 1 schedules exactly min(M, N) = {k} sensors")
        if mapping == "assign":
            hit = channel[..., None] == np.arange(m)
            return np.where(hit, 1.0, -1.0).reshape(*channel.shape[:-1], n * m)
        if (np.sort(np.where(channel >= 0, channel, m), -1)[..., :k] != np.arange(k)).any():
            raise _not_in_image(mapping, "the sort mapping uses channels 0..min(M, N)-1")
        return np.where(channel >= 0, 1.0 - channel / k, -1.0)
    if mapping == "pack":
        return _pack_virtual(scenario, channel, power, m, p_max, weight, csi, radio)
    if scenario == 2:
        sent = (channel >= 0) & (power > 0)
        p = _signed(np.where(sent, power / p_max, 0.0))
        if mapping == "naive":
            level = np.where(sent, channel + 1, 0)
            first = _signed((level + 0.5) / (m + 1))
            return np.stack([first, p], -1).reshape(*channel.shape[:-1], 2 * n)
        b = channel_bits(m)
        code = np.where(sent, channel + 1, 0)
        bits = (code[..., None] >> np.arange(b - 1, -1, -1)) & 1
        return np.concatenate([np.where(bits > 0, 1.0, -1.0), p[..., None]], -1).reshape(
            *channel.shape[:-1], n * (b + 1))
    total = power.sum(-1)  # scenario 3, the paper's split
    top = power.max(-1, keepdims=True)
    weights = np.divide(power, top, out=np.zeros_like(power), where=top > 0)
    out = np.concatenate([_signed(weights), _signed(total / p_max)[..., None]], -1)
    return out.reshape(*power.shape[:-2], n * (m + 1))


def _pack_virtual(scenario, channel, power, m, p_max, weight, csi, radio) -> np.ndarray:
    """The first of these explanations of each row that maps back to it, simplest first:
    (1) every channel allowed at full power, priorities the given weights' (``loose``);
    (2) the same with one sensor visited first: its priority :data:`RAISE_MARGINS` above the
    largest, else its weight raised to ``2 max(w) + 1`` (the teacher's); (3) with
    one sensor's channels all forbidden; (4) the sensors whose channel or power differ from
    (1)'s plan restricted to theirs (off: no channel), the others loose; (5) every sensor
    restricted to its channel and power (``strict``, returned where none maps back). (2) and
    (3) are how ``core.teacher`` finds most of its plans: explained so, a learner regressed on
    them changes one sensor's priority or mask rather than every sensor's."""
    if weight is None or csi is None or radio is None:
        raise ValueError("weight: the inverse of 'pack' needs the packing weights, csi and radio")
    if scenario == 3:
        channel, power = _one_channel(power)
    batch, n = channel.shape[:-1], channel.shape[-1]
    channel, power = channel.reshape(-1, n), power.reshape(-1, n)
    b = len(channel)
    csi = np.broadcast_to(np.asarray(csi, dtype=np.float64), (*batch, n, m)).reshape(b, n, m)
    weight = np.broadcast_to(np.asarray(weight, dtype=np.float64), (*batch, n)).reshape(b, n)
    power = np.where(channel >= 0, power, 0.0)
    strict = np.where(channel[..., None] == np.arange(m), 1.0, -1.0)  # (B, N, M)
    full = np.full(power.shape, p_max)

    def priority_of(w):
        log_w = np.log(w)
        return np.clip((log_w - log_w.mean(-1, keepdims=True)) / PRIORITY_SCALE, -1.0, 1.0)

    def virtual(prio, p, scores):
        # Full power reads as 1, not POWER_REACH: the power entry maps to p_max from
        # POWER_REACH up, so a learner regressed on this target keeps a margin there (at
        # POWER_REACH exactly, any error below it would lower the cap).
        cap = np.where(p >= p_max, 1.0, POWER_REACH * _signed(p / p_max))
        return np.concatenate([prio[..., None], cap[..., None], scores], -1).reshape(
            *prio.shape[:-1], n * (m + 2))

    def back_of(actions):  # (B, K, D) -> channel, power (B, K, N) of their plans
        k = actions.shape[1]
        back = map_pack(actions.reshape(b * k, -1), scenario, n, m, np.repeat(csi, k, axis=0),
                        radio)
        c, p = (back.channel, back.power) if scenario == 2 else _one_channel(back.power)
        return c.reshape(b, k, n), np.where(c >= 0, p, 0.0).reshape(b, k, n)

    prio = priority_of(weight)
    ones = np.ones_like(strict)
    loose = virtual(prio, full, ones)  # (B, D)
    loose_c, loose_p = back_of(loose[:, None])
    eye = np.eye(n, dtype=bool)
    raised_w = np.where(eye, 2.0 * weight.max(-1, keepdims=True)[:, :, None] + 1.0,
                        weight[:, None, :])  # (B, N, N): row j has sensor j first
    raised_p = [priority_of(raised_w)]
    # The same with a margin: sensor j's priority RAISE_MARGINS above the largest (where its
    # plan is the same, a learner's error of less than that cannot reorder it).
    for margin in RAISE_MARGINS:
        raised_p.insert(-1, np.where(eye, prio.max(-1)[:, None, None] + margin, prio[:, None, :]))
    raised = np.concatenate([virtual(np.clip(r, -1.0, 1.0),
                                     np.broadcast_to(full[:, None], raised_w.shape),
                                     np.broadcast_to(ones[:, None], (b, n, n, m)))
                             for r in raised_p], axis=1)
    excluded = virtual(np.broadcast_to(prio[:, None], (b, n, n)),
                       np.broadcast_to(full[:, None], (b, n, n)),
                       np.where(eye[None, :, :, None], -1.0, 1.0) * np.ones((b, 1, 1, m)))
    differ = ~((loose_c[:, 0] == channel) & np.isclose(loose_p[:, 0], power))  # (B, N)
    mixed = virtual(prio, np.where(differ, power, p_max), np.where(differ[..., None], strict, 1.0))
    tries = np.concatenate([loose[:, None], raised, excluded, mixed[:, None]], axis=1)
    c, p = back_of(tries)
    same = ((c == channel[:, None]) & np.isclose(p, power[:, None])).all(-1)  # (B, K)
    first = np.argmax(same, axis=-1)
    chosen = tries[np.arange(b), first]
    out = np.where(same.any(-1)[:, None], chosen, virtual(prio, power, strict))
    return out.reshape(*batch, n * (m + 2))


def _one_channel(power: np.ndarray):
    """(..., N, M) power matrix with at most one channel per sensor -> channel, power (..., N)."""
    if ((power > 0).sum(-1) > 1).any():
        raise _not_in_image("pack", "pack uses one channel per sensor")
    channel = np.where(power.max(-1) > 0, power.argmax(-1), -1)
    return channel, power.max(-1)

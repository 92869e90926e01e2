"""Virtual action (the actor's continuous output) -> real allocation, batched.

The layout is sensor-major (DESIGN, "Action mapping"). ``clamp`` is to [-1, 1]. Every function
takes a leading batch shape ``...`` and returns an :class:`Allocation`.

| scenario          | virtual dims       | real action                                     |
|-------------------|--------------------|-------------------------------------------------|
| 1                 | N                  | top min(M, N) sensors -> channels 0..M-1, p_max |
| 2 (proposed)      | N (b+1), b=ceil(log2(M+1)) | b bits -> channel code, power p_max (a+1)/2 |
| 2 (naive)         | 2 N                | level floor((a+1)/2 (M+1)) -> channel, power    |
| 3                 | N (M+1)            | total power split over channels by weights      |
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SCENARIOS = (1, 2, 3)
MAPPINGS = ("proposed", "naive")


@dataclass(frozen=True)
class Allocation:
    """A real resource allocation for a batch of slots.

    Attributes
    ----------
    channel : (..., N) int or None
        Channel of each sensor, -1 = not scheduled (scenarios 1 and 2); None in scenario 3.
    power : (..., N) or (..., N, M) float
        Transmit power in watts: per sensor (scenarios 1, 2), per sensor and channel (3).
    """

    channel: np.ndarray | None
    power: np.ndarray

    def __getitem__(self, index) -> "Allocation":
        """The allocation of one batch element (or a slice of the batch)."""
        return Allocation(None if self.channel is None else self.channel[index], self.power[index])


def channel_bits(n_channels: int) -> int:
    """b = ceil(log2(M + 1)) bits encode the M + 1 choices (no channel, channel 1..M)."""
    return max(1, math.ceil(math.log2(n_channels + 1)))


def virtual_dim(scenario: int, n_sensors: int, n_channels: int, mapping: str = "proposed") -> int:
    """Size D of the virtual action (the actor's mean output) for a scenario and mapping."""
    check_scenario(scenario, mapping)
    if scenario == 1:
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
    if mapping == "naive" and scenario != 2:
        raise ValueError("mapping: 'naive' exists only for scenario 2")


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
    n_sensors = action.shape[-1]
    ranked = np.argsort(-action, axis=-1, kind="stable")  # stable: lower index wins ties
    k = min(n_channels, n_sensors)
    channel = np.full(action.shape, -1, dtype=np.int64)
    np.put_along_axis(channel, ranked[..., :k], np.arange(k), axis=-1)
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


def to_allocation(
    scenario: int, action, n_sensors: int, n_channels: int, p_max: float, mapping: str = "proposed"
) -> Allocation:
    """Dispatch to the mapping of ``scenario`` (and ``mapping`` for scenario 2)."""
    check_scenario(scenario, mapping)
    if scenario == 1:
        action = np.asarray(action, dtype=np.float64)
        if action.shape[-1:] != (n_sensors,):
            raise ValueError(f"action: expected last dim {n_sensors}, got {action.shape}")
        return map_oma(action, n_channels, p_max)
    if scenario == 2:
        fn = map_sic_proposed if mapping == "proposed" else map_sic_naive
        return fn(action, n_sensors, n_channels, p_max)
    return map_irc(action, n_sensors, n_channels, p_max)

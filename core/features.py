"""The per-system constants that the project's structured actors read their features from.

A structured actor (``training.actors``) is the same network for every system; what makes it
one system's actor is three small arrays, computed here from the system spec:

- ``log_urgency`` (N, TAU_CAP + 1) float32: ``log(J_n(tau + 1) - J_n(1))`` for tau = 0..TAU_CAP
  (tau = 0 reads as tau = 1; tau above TAU_CAP reads as TAU_CAP), from the cost table;
- ``gain_norm`` (2,) float32: the centre and half-width of the spec's log10 gain levels, which
  standardise ``log10 g``;
- ``radio`` (3,) float32: ``[p_max / noise (1/W-gain), blocklength, rate (bits/use)]``, from
  which the decoding success at full power follows (``core.bler``'s approximation).

An actor with next-slot features (``training.actors.SystemFeatures(next_slot=True)``) reads two
more (:data:`NEXT_SLOT_CONSTANTS`):

- ``next_ok`` (N, M, H) float32: the success at full power one slot on, given the pair's gain
  level now, ``sum_j P_nm[i, j] (1 - eps(g_j p_max / noise))`` (``core.bler``, exact), per
  level i: what waiting a slot does to the pair;
- ``log_levels`` (H,) float32: ``log10`` of the gain levels, by which the graph finds the level
  of a gain (the nearest in log).

A value generalist (``training.value_generalist``: after-state values, the ``value`` mapping)
reads one more (:data:`VALUE_CONSTANTS`):

- ``log_cost`` (N, TAU_CAP + 1) float32: ``log(J_n(tau) / J_n(1))`` for tau = 0..TAU_CAP (tau
  = 0 reads as tau = 1), how far each sensor's cost has grown with its AoI (``log_urgency``
  says how fast, relative to the state's other sensors).

A per-system export bakes them into the ONNX graph; a generalist graph takes them as inputs of
these names, and ``core.bake`` turns those inputs into the graph's constants for one system.
"""

from __future__ import annotations

import numpy as np

from core.bler import block_error_rate
from core.plant import CostTable

TAU_CAP = 100  # AoI above this reads as TAU_CAP in the features
LOG_URGENCY_CLIP = 700.0  # |log urgency| beyond this (0 or inf urgency) reads as this
CONSTANTS = ("log_urgency", "gain_norm", "radio")
NEXT_SLOT_CONSTANTS = ("next_ok", "log_levels")
VALUE_CONSTANTS = ("log_cost",)


def constant_names(next_slot: bool, value: bool = False) -> tuple[str, ...]:
    """The constants an actor reads, in its graph's input order: :data:`CONSTANTS`, then
    :data:`NEXT_SLOT_CONSTANTS` with next-slot features, then :data:`VALUE_CONSTANTS` for a
    value generalist (which has next-slot features)."""
    names = CONSTANTS + NEXT_SLOT_CONSTANTS if next_slot or value else CONSTANTS
    return names + VALUE_CONSTANTS if value else names


def log_cost_table(costs: CostTable, n_sensors: int, tau_max: int) -> np.ndarray:
    """(N, tau_max + 1) float32 ``log(J_n(tau) / J_n(1))`` for tau = 0..tau_max (tau = 0 reads
    as 1); a zero-cost plant's row reads 0."""
    tau = np.maximum(np.arange(tau_max + 1), 1)
    log_j = costs.log_cost(np.broadcast_to(tau[:, None], (tau.size, n_sensors))).T
    with np.errstate(invalid="ignore"):
        return np.nan_to_num(log_j - log_j[:, 1:2], nan=0.0).astype(np.float32)


def feature_constants(spec, costs: CostTable | None = None) -> dict[str, np.ndarray]:
    """The arrays of the module docstring, by name (:func:`constant_names` of both), for
    ``spec``.

    Parameters
    ----------
    spec : core.spec.SystemSpec
    costs : CostTable of ``spec``'s plants, when the caller has one (it is extended here).
    """
    costs = CostTable(spec.plant_matrices()) if costs is None else costs
    costs.extend(TAU_CAP + 1)
    table = costs.table[:, : TAU_CAP + 2]
    urgency = table[:, 2:] - table[:, 1:2]  # J(tau + 1) - J(1), tau = 1..TAU_CAP
    with np.errstate(divide="ignore", invalid="ignore"):
        log_urgency = np.clip(np.nan_to_num(np.log(urgency), nan=LOG_URGENCY_CLIP),
                              -LOG_URGENCY_CLIP, LOG_URGENCY_CLIP)
    log_urgency = np.concatenate([log_urgency[:, :1], log_urgency], 1)
    logs = np.log10(spec.gain_levels_array)
    centre = (logs.max() + logs.min()) / 2
    scale = max((logs.max() - logs.min()) / 2, 0.5)
    r = spec.radio
    ok = 1.0 - block_error_rate(spec.gain_levels_array * (r.p_max_w / r.noise_w), r.blocklength,
                                r.rate)
    return {"log_urgency": log_urgency.astype(np.float32),
            "gain_norm": np.array([centre, scale], dtype=np.float32),
            "radio": np.array([r.p_max_w / r.noise_w, r.blocklength, r.rate], dtype=np.float32),
            "next_ok": (spec.transitions_array @ ok).astype(np.float32),
            "log_levels": logs.astype(np.float32),
            "log_cost": log_cost_table(costs, spec.n_sensors, TAU_CAP)}

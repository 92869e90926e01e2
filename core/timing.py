"""Table IV's measurement: the decision time per slot of a model folder.

``training.sweep``'s Table IV and ``benchmarks/decision_compute.py`` time the service's
whole decision (``core.decision``) with this.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from core.artifact import ACTOR_FILE, CARD_FILE, Card, open_session
from core.decision import Decider
from core.spec import SystemSpec


def decision_times(folder, states: int = 60, seed: int = 0) -> dict:
    """Median ms per slot (batch 1) of a model folder's onnxruntime call (``onnx``), of the
    service's whole decision with the actor (``actor``: actor, mapping, failure
    probabilities, expected cost: ``core.decision``, as the service decides) and with the
    greedy (``greedy``), on the same random states, interleaved so that load drifts hit all
    alike."""
    folder = Path(folder)
    card = Card.model_validate_json((folder / CARD_FILE).read_bytes())
    spec = SystemSpec.model_validate(card.system)
    model = Decider(open_session(folder / ACTOR_FILE), spec, card.scenario, card.mapping)
    rng = np.random.default_rng(seed)
    n, m, levels = spec.n_sensors, spec.n_channels, spec.gain_levels_array
    aoi = rng.integers(1, 5, (states, 1, n))
    csi = levels[rng.integers(0, levels.size, (states, 1, n, m))]
    model.decide(aoi[0], csi[0], 0, "actor")  # warm the session and the cost table
    times = {"actor": [], "greedy": [], "onnx": []}
    for a, c in zip(aoi, csi):
        for name in ("actor", "greedy"):
            t0 = time.perf_counter()
            model.decide(a, c, 0, name)
            times[name].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        model.actor_action(a, c)
        times["onnx"].append(time.perf_counter() - t0)
    return {k: 1e3 * float(np.median(v)) for k, v in times.items()}

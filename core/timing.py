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


class _Replay:
    """A stand-in onnxruntime session answering with a given action."""

    action = None

    def run(self, names, feed):
        return [self.action]


def decision_times(folder, states: int = 60, seed: int = 0) -> dict:
    """Median ms per slot (batch 1) of a model folder, on the same random states, interleaved
    so that load drifts hit all alike:

    - ``actor``: the service's whole decision with the actor (onnxruntime, mapping, failure
      probabilities, expected cost: ``core.decision``, as the service decides);
    - ``onnx``: the onnxruntime call alone;
    - ``non_ort``: the decision without onnxruntime (the same actions replayed by a stand-in
      session: the mapping, decoding and cost alone);
    - ``greedy``: the decision with ``policy=greedy``.
    """
    folder = Path(folder)
    card = Card.model_validate_json((folder / CARD_FILE).read_bytes())
    spec = SystemSpec.model_validate(card.system)
    model = Decider(open_session(folder / ACTOR_FILE), spec, card.scenario, card.mapping)
    replay = Decider(_Replay(), spec, card.scenario, card.mapping, model.costs)
    rng = np.random.default_rng(seed)
    n, m, levels = spec.n_sensors, spec.n_channels, spec.gain_levels_array
    aoi = rng.integers(1, 5, (states, 1, n))
    csi = levels[rng.integers(0, levels.size, (states, 1, n, m))]
    actions = [model.actor_action(a, c) for a, c in zip(aoi, csi)]
    for a, c, x in zip(aoi[:3], csi[:3], actions):  # warm the kernels and the cost table
        replay.session.action = x
        model.decide(a, c, 0, "actor"), replay.decide(a, c, 0, "actor")
        model.decide(a, c, 0, "greedy")
    times = {"actor": [], "onnx": [], "non_ort": [], "greedy": []}
    for a, c, x in zip(aoi, csi, actions):
        replay.session.action = x
        for kind, fn in (("actor", lambda: model.decide(a, c, 0, "actor")),
                         ("onnx", lambda: model.actor_action(a, c)),
                         ("non_ort", lambda: replay.decide(a, c, 0, "actor")),
                         ("greedy", lambda: model.decide(a, c, 0, "greedy"))):
            t0 = time.perf_counter()
            fn()
            times[kind].append(time.perf_counter() - t0)
    return {k: 1e3 * float(np.median(v)) for k, v in times.items()}

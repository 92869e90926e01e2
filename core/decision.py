"""One model's decision for a batch of states: the actor (or a baseline), its mapping to a
real allocation, the exact failure probabilities and the expected next-slot cost.

What the service answers per request and what Table IV times (``training.sweep``), in one
place. The actor is any object with onnxruntime's ``run`` (``core.artifact.open_session``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from core.access import failure_of
from core.mapping import Allocation, to_allocation
from core.plant import CostTable
from core.policies import ACTOR, BASELINES, make_policy

#: A decision runs in chunks of at most this many states x N x N x M (the size of the SIC
#: packing's candidate tensors), so that its memory is bounded whatever the batch.
CHUNK_WORK = 2**18

#: A batch is split across threads (``Decider.decide``'s ``parts``) only where each part is
#: expected to take at least this many seconds (by the policy's time per state so far):
#: shorter parts lose more to the threads' hand-offs and the GIL than they gain.
MIN_PART_SECONDS = 2e-3


class NonFiniteAction(ValueError):
    """The actor returned NaN or inf: the model's fault, not the state's."""


class UnavailablePolicy(ValueError):
    """A baseline that is unknown or could not be built for this system."""


@dataclass(frozen=True)
class Decision:
    """Allocations of a batch of B states, with exact failure probabilities and costs."""

    allocation: Allocation  # channel (B, N) or None; power (B, N) or (B, N, M), watts
    failure: np.ndarray  # (B, N)
    expected_cost: np.ndarray  # (B,)


class Decider:
    """The decision of one model: its actor ``session`` (inputs ``aoi``, ``csi``, output
    ``action``), the system ``spec``, its ``scenario`` and ``mapping``, and the baselines.

    ``costs`` (the spec's cost table, built if None) grows itself thread-safely.
    """

    def __init__(self, session, spec, scenario: int, mapping: str,
                 costs: CostTable | None = None):
        self.session, self.spec, self.scenario, self.mapping = session, spec, scenario, mapping
        self.n_sensors, self.n_channels = spec.n_sensors, spec.n_channels
        self.radio = spec.radio
        self.p_max_w = self.radio.p_max_w
        self.costs = CostTable(spec.plant_matrices()) if costs is None else costs
        self._seconds_per_state: dict[str, float] = {}  # policy -> its last chunk's
        self.baselines, self.baseline_errors = {}, {}
        for name in BASELINES:
            try:
                self.baselines[name] = make_policy(name, spec, scenario, self.costs)
            except Exception as exc:  # a baseline that cannot be built is just not offered
                self.baseline_errors[name] = f"{type(exc).__name__}: {exc}"

    def policy(self, name: str):
        """The baseline ``name``, or :class:`UnavailablePolicy` saying why not."""
        try:
            return self.baselines[name]
        except KeyError:
            raise UnavailablePolicy(self.baseline_errors.get(name, "unknown policy")) from None

    def actor_action(self, aoi: np.ndarray, csi: np.ndarray) -> np.ndarray:
        """The actor's mean virtual action (B, D) float32 for aoi (B, N), csi (B, N, M)."""
        feed = {"aoi": aoi.astype(np.float32), "csi": csi.astype(np.float32)}
        return self.session.run(["action"], feed)[0]

    def decide(self, aoi: np.ndarray, csi: np.ndarray, slot, policy: str,
               parts: int = 1, map_fn=map) -> Decision:
        """Allocate B slots: aoi (B, N) int64, csi (B, N, M) float64, slot int or (B,) ints;
        ``policy``: ``"actor"`` or a baseline name.

        Computed in chunks of :data:`CHUNK_WORK` (rows are independent: the same numbers as
        one call), so the memory of a batch is bounded by its chunk, not by B. ``parts`` > 1
        splits a batch into at least that many chunks where each would take at least
        :data:`MIN_PART_SECONDS`, and ``map_fn`` computes the chunks: an executor's ``map``
        runs them on its threads (the actor's session and the compiled kernels release the
        GIL).
        """
        n, m = self.n_sensors, self.n_channels
        rows = max(1, CHUNK_WORK // (n * n * m))
        per_state = self._seconds_per_state.get(policy, 0.0)
        if parts > 1 and per_state * len(aoi) >= parts * MIN_PART_SECONDS:
            rows = min(rows, -(-len(aoi) // parts))
        if len(aoi) <= rows:
            return self._decide(aoi, csi, slot, policy)
        slot = np.broadcast_to(np.asarray(slot), aoi.shape[:1])
        chunks = [slice(i, i + rows) for i in range(0, len(aoi), rows)]
        done = list(map_fn(lambda s: self._decide(aoi[s], csi[s], slot[s], policy), chunks))
        channel = [d.allocation.channel for d in done]
        allocation = Allocation(None if channel[0] is None else np.concatenate(channel),
                                np.concatenate([d.allocation.power for d in done]))
        return Decision(allocation, np.concatenate([d.failure for d in done]),
                        np.concatenate([d.expected_cost for d in done]))

    def _decide(self, aoi: np.ndarray, csi: np.ndarray, slot, policy: str) -> Decision:
        start = time.perf_counter()
        decision = self._compute(aoi, csi, slot, policy)
        self._seconds_per_state[policy] = (time.perf_counter() - start) / len(aoi)
        return decision

    def _compute(self, aoi: np.ndarray, csi: np.ndarray, slot, policy: str) -> Decision:
        if policy == ACTOR:
            action = self.actor_action(aoi, csi)
            if not np.isfinite(action).all():
                raise NonFiniteAction("the actor returned non-finite actions for this state")
            allocation = to_allocation(self.scenario, action, self.n_sensors, self.n_channels,
                                       self.p_max_w, self.mapping, csi=csi, radio=self.radio,
                                       aoi=aoi, costs=self.costs)
        else:
            allocation = self.policy(policy)(aoi, csi, slot)
        failure = allocation.failure  # where the mapping or policy computed it already
        if failure is None:
            failure = failure_of(self.scenario, csi, allocation, self.radio)
        return Decision(allocation, failure, self.costs.expected_next(aoi, failure))

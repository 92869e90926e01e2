"""The real world around the allocator, simulated slot by slot for K policies in lockstep.

This module is the physics of the client and knows nothing about HTTP or rerun: plants, the
sensors' Kalman filters, the Markov channels, the decoding of every scheduled packet (with
:func:`core.access.decode` and :func:`core.access.sample_delivery`, the same code the service
uses for its probabilities), the remote MMSE estimator and the AoI.

Timing (DESIGN, "AoI and cost"; paper Sec. II-D). At the start of slot ``t`` the remote
estimator holds the prediction ``x_hat(t) = A x_hat_plus(t-1)``, whose error covariance is
``f^{tau(t)}(P_bar)`` with ``tau(t) >= 1``; this is the estimate the allocation is decided on,
and its MSE is the slot's cost ``J(t) = sum_n Tr(f_n^{tau_n(t)}(P_bar_n))``. Sensor n sends its
Kalman posterior ``x^s_n(t)``; on delivery ``x_hat_plus(t) = x^s(t)`` and ``tau(t+1) = 1``,
otherwise ``x_hat_plus(t) = x_hat(t)`` and ``tau(t+1) = tau(t) + 1``. Then
``x(t+1) = A x(t) + w(t)``. (core.env scores step t with J(tau(t+1)), the same sequence one
slot later: long-run averages agree.)

Numerics. The plants are open-loop unstable (rho(A) > 1), so ``x(t)`` grows like rho^t and
``x_hat - x`` computed from two huge numbers loses every digit after ~150 slots. The errors are
therefore simulated directly (exactly, whatever the state's size)::

    e(t)   = x_hat(t) - x(t),       e(t+1)   = A e_plus(t) - w(t)
    e_s(t) = x^s(t) - x(t),         e_s(t+1) = (I - K C)(A e_s(t) - w(t)) + K v(t+1)

with ``e_plus = e_s`` on delivery, else ``e``. The sensor's filter runs with the steady-state
gain ``K`` and starts in its stationary regime (``e_s ~ N(0, P_bar)``), so its error covariance
is exactly ``P_bar`` in every slot, as the paper assumes, and ``E|e_n(t)|^2 = J_n(tau_n(t))``.
For display only, the true state is carried in a frame re-anchored per sensor: ``x'`` follows
``x'(t+1) = A x'(t) + w(t)`` and is reset to 0 when ``|x'|_inf`` exceeds ``anchor_bound`` (a
shift of the origin along the free response ``A^k c``, which every recursion above is invariant
to); the estimates shown are ``x' + e``.

Common random numbers: the streams of :func:`core.streams.stream_seeds` (start, channel steps,
decoding, process noise, measurement noise, initial errors), each drawing the same amount every
slot whatever the policies do. :class:`core.env.Simulator` takes its start, channel and
decoding streams from the same function, so a policy run here sees the same channel path and
decoding luck as in ``core.env`` and ``core.evaluate`` (a test holds the two to it).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from core.access import UNSCHEDULED, decode, sample_delivery
from core.channel import MarkovChannels
from core.mapping import Allocation, check_scenario
from core.plant import CostTable, steady_state_filter
from core.streams import BlockDraws, stream_seeds

_BLOCK = 256  # slots of random numbers drawn per generator call (same numbers as one by one)


def _mv(mats: np.ndarray, vecs: np.ndarray) -> np.ndarray:
    """Batched matrix-vector product: (N, a, b) with (..., N, b) -> (..., N, a)."""
    return (mats @ vecs[..., None])[..., 0]


def _psd_sqrt(x: np.ndarray) -> np.ndarray:
    """Symmetric square root of a PSD matrix (works for singular W)."""
    s, u = np.linalg.eigh((x + x.T) / 2)
    return (u * np.sqrt(np.clip(s, 0.0, None))) @ u.T


@dataclass
class SlotRecord:
    """What happened in one slot, for the K policies (index 0..K-1), at its start and end.

    Attributes
    ----------
    slot : int
    csi : (N, M) power gains of the slot (the same for every policy).
    aoi : (K, N) int, tau(t) >= 1, what each policy saw.
    mse : (K, N) covariance-trace MSE ``Tr(f^tau(P_bar))`` per sensor.
    sq_error : (K, N) actual squared error ``|x_hat - x|^2`` per sensor.
    power : (K, N, M) transmit power in watts per sensor and channel (scenarios 1, 2: on the
        sensor's channel; scenario 1 always at p_max).
    failure : (K, N) exact failure probability of each sensor's packet (1 if not scheduled).
    scheduled, delivered : (K, N) bool.
    state : (N, L) true state in the display frame (padded with 0 beyond each plant's l_n).
    estimate : (K, N, L) remote estimates ``x_hat(t)`` in the same frame.
    """

    slot: int
    csi: np.ndarray
    aoi: np.ndarray
    mse: np.ndarray
    sq_error: np.ndarray
    power: np.ndarray
    failure: np.ndarray
    scheduled: np.ndarray
    delivered: np.ndarray
    state: np.ndarray
    estimate: np.ndarray


class World:
    """Plants, sensors, channels and remote estimators of one system, K policies in lockstep.

    Parameters
    ----------
    plants : sequence of N (A, C, W, V) tuples (``SystemSpec.plant_matrices()``); the plants
        may have different state and measurement sizes.
    transitions : (N, M, H, H) row-stochastic channel transition matrices.
    gain_levels : (H,) power gains.
    radio : anything with ``p_max_w``, ``noise_w``, ``blocklength`` and ``rate`` (watts).
    scenario : 1, 2 or 3.
    n_policies : K, the number of policies simulated side by side on the same randomness.
    seed : int or SeedSequence; the whole trace is a deterministic function of it and of the
        allocations.
    anchor_bound : display frame reset threshold for the true state (see module docstring).
    """

    def __init__(self, plants, transitions, gain_levels, radio, scenario: int,
                 n_policies: int = 1, seed=0, anchor_bound: float = 20.0):
        check_scenario(scenario)
        if n_policies < 1:
            raise ValueError(f"n_policies: must be >= 1, got {n_policies}")
        self.scenario, self.radio, self.anchor_bound = scenario, radio, float(anchor_bound)
        self.channels = MarkovChannels(transitions, gain_levels)
        n, m = self.channels.shape
        if len(plants) != n:
            raise ValueError(f"plants: expected {n} (one per sensor of transitions), "
                             f"got {len(plants)}")
        self.n_sensors, self.n_channels, self.n_policies = n, m, n_policies
        self.costs = CostTable(plants)
        self.state_dims = [np.atleast_2d(p[0]).shape[0] for p in plants]
        self._build_plants(plants)
        streams = stream_seeds(seed)
        l, r = self.l_max, self.r_max
        self.levels = self.channels.initial(np.random.default_rng(streams["start"]).random((n, m)))
        self._channel = BlockDraws([streams["channel"]], (n, m), block=_BLOCK)
        self._decoding = BlockDraws([streams["decoding"]], (n,), block=_BLOCK)
        self._process = BlockDraws([streams["process"]], (n, l), normal=True, block=_BLOCK)
        self._measurement = BlockDraws([streams["measurement"]], (n, r), normal=True,
                                       block=_BLOCK)
        # Stationary start: e_s(-1) ~ N(0, P_bar), e(0) = A e_s(-1) - w(-1), tau(0) = 1.
        init = np.random.default_rng(streams["initial"])
        es_prev = _mv(self._pbar_half, init.standard_normal((n, l)))
        w_prev = _mv(self._w_half, init.standard_normal((n, l)))
        v0 = _mv(self._v_half, init.standard_normal((n, r)))
        e0 = _mv(self._a, es_prev) - w_prev
        self.sensor_error = _mv(self._ikc, e0) + _mv(self._gain, v0)
        self.error = np.broadcast_to(e0, (n_policies, n, l)).copy()
        self.aoi = np.ones((n_policies, n), dtype=np.int64)
        self.state = np.zeros((n, l))  # display frame
        self.slot = 0

    @classmethod
    def from_spec(cls, spec, scenario: int, n_policies: int = 1, seed=0, **kwargs) -> World:
        """A world for a :class:`core.spec.SystemSpec`."""
        return cls(spec.plant_matrices(), spec.transitions_array, spec.gain_levels_array,
                   spec.radio, scenario, n_policies, seed, **kwargs)

    # ------------------------------------------------------------------------ set-up
    def _build_plants(self, plants) -> None:
        """Pad every plant to (L, R) = the largest sizes, so one batched matmul steps them all."""
        mats = [tuple(np.atleast_2d(np.asarray(x, dtype=np.float64)) for x in p) for p in plants]
        n = len(mats)
        l = max(p[0].shape[0] for p in mats)
        r = max(p[1].shape[0] for p in mats)
        self.l_max, self.r_max = l, r
        a, w_half, v_half = np.zeros((n, l, l)), np.zeros((n, l, l)), np.zeros((n, r, r))
        gain, pbar_half = np.zeros((n, l, r)), np.zeros((n, l, l))
        ikc = np.broadcast_to(np.eye(l), (n, l, l)).copy()
        for i, (A, C, W, V) in enumerate(mats):
            li, ri = A.shape[0], C.shape[0]
            p_bar, k = steady_state_filter(A, C, W, V)
            a[i, :li, :li], gain[i, :li, :ri] = A, k
            w_half[i, :li, :li], v_half[i, :ri, :ri] = _psd_sqrt(W), _psd_sqrt(V)
            pbar_half[i, :li, :li] = _psd_sqrt(p_bar)
            ikc[i, :li, :li] = np.eye(li) - k @ C
        self._a, self._gain, self._ikc = a, gain, ikc
        self._w_half, self._v_half, self._pbar_half = w_half, v_half, pbar_half

    # ------------------------------------------------------------------------ stepping
    @property
    def csi(self) -> np.ndarray:
        """(N, M) channel power gains of the current slot."""
        return self.channels.gains(self.levels)

    def observe(self) -> tuple[np.ndarray, np.ndarray]:
        """What the allocator sees now: AoI (K, N) ints >= 1 and CSI (N, M) power gains."""
        return self.aoi.copy(), self.csi

    def power_matrix(self, allocation: Allocation) -> np.ndarray:
        """(..., N, M) transmit power in watts of a (batched) allocation, for display."""
        if self.scenario == 3:
            return np.asarray(allocation.power, dtype=np.float64)
        channel = np.asarray(allocation.channel)
        power = np.full(channel.shape, self.radio.p_max_w) if self.scenario == 1 \
            else np.asarray(allocation.power, dtype=np.float64)
        onehot = channel[..., None] == np.arange(self.n_channels)
        return np.where(onehot, power[..., None], 0.0)

    def step(self, allocations: Sequence[Allocation]) -> SlotRecord:
        """Play one slot with one allocation (unbatched, N sensors) per policy; advance."""
        if len(allocations) != self.n_policies:
            raise ValueError(f"allocations: expected {self.n_policies}, got {len(allocations)}")
        k, n, m = self.n_policies, self.n_sensors, self.n_channels
        csi = self.csi
        batch = Allocation(
            None if self.scenario == 3 else np.stack([np.asarray(a.channel) for a in allocations]),
            np.stack([np.asarray(a.power, dtype=np.float64) for a in allocations]),
        )
        decoding = decode(self.scenario, np.broadcast_to(csi, (k, n, m)), batch, self.radio)
        failure = decoding.failure()
        scheduled = decoding.order != UNSCHEDULED
        u = self._decoding.next()[0]  # one uniform per sensor, drawn whatever the allocation
        delivered = sample_delivery(decoding, np.broadcast_to(u, (k, n)))
        # An estimator that never hears from an unstable plant overflows to inf (and its cost
        # too): the honest value of a diverging estimate, without a warning per slot.
        with np.errstate(over="ignore", invalid="ignore"):
            record = SlotRecord(
                slot=self.slot, csi=csi, aoi=self.aoi.copy(), mse=self.costs(self.aoi),
                sq_error=np.einsum("kni,kni->kn", self.error, self.error),
                power=self.power_matrix(batch),
                failure=failure, scheduled=scheduled, delivered=delivered,
                state=self.state.copy(), estimate=self.state[None] + self.error,
            )
            self._advance(delivered)  # slot t -> t + 1
        return record

    def _advance(self, delivered: np.ndarray) -> None:
        """Remote estimator, AoI, plant, sensor and channels from slot t to t + 1."""
        w = _mv(self._w_half, self._process.next()[0])
        v = _mv(self._v_half, self._measurement.next()[0])
        e_plus = np.where(delivered[..., None], self.sensor_error[None], self.error)
        self.error = _mv(self._a, e_plus) - w[None]
        self.aoi = np.where(delivered, 1, self.aoi + 1)
        prior_error = _mv(self._a, self.sensor_error) - w
        self.sensor_error = _mv(self._ikc, prior_error) + _mv(self._gain, v)
        self.state = _mv(self._a, self.state) + w
        far = np.abs(self.state).max(-1) > self.anchor_bound
        self.state[far] = 0.0
        self.levels = self.channels.step(self.levels, self._channel.next()[0])
        self.slot += 1


class LocalPolicy:
    """A policy evaluated in this process: ``fn(aoi (B, N), csi (B, N, M), slot)`` batched, as
    :mod:`core.policies` defines them; used for tests and for runs without a service."""

    def __init__(self, name: str, fn: Callable[..., Allocation]):
        self.name, self._fn = name, fn
        self.source = "local"
        self.latency_ms: float | None = None
        self.failure: np.ndarray | None = None  # no prediction to compare with

    def allocate(self, aoi: np.ndarray, csi: np.ndarray, slot: int) -> Allocation:
        return self._fn(aoi[None], csi[None], slot)[0]

"""Plants and the remote estimation cost: steady-state local Kalman filter and Tr(f^tau(P_bar)).

Sensor n runs a Kalman filter in steady state with posterior covariance ``P_bar_n``. When the
remote estimator last heard from it ``tau`` slots ago, its error covariance is
``f_n^tau(P_bar_n)`` with ``f_n(X) = A_n X A_n^T + W_n`` and the cost is the trace of that.
"""

from __future__ import annotations

import threading

import numpy as np
from scipy.linalg import solve_discrete_are

from core import kernels

#: Largest AoI an allocation request may carry (slots): the service rejects more, the client
#: sends more as this. The cost of an unstable plant overflows to inf long before, so the
#: policy's view of the state is the same.
MAX_AOI = 10_000

#: Costs from here up may have overflowed (the table saturates at the largest float).
HUGE_COST = 1e300


def steady_state_filter(A, C, W, V) -> tuple[np.ndarray, np.ndarray]:
    """Posterior error covariance ``P_bar`` (l, l) and gain ``K`` (l, r) of the steady-state
    Kalman filter.

    The prior ``P`` solves the filtering DARE
    ``P = A P A^T - A P C^T (C P C^T + V)^-1 C P A^T + W``; then ``K = P C^T (C P C^T + V)^-1``
    and the posterior is ``P_bar = P - K C P`` (symmetrised).

    Parameters
    ----------
    A : (l, l) array, C : (r, l) array, W : (l, l) PSD array, V : (r, r) PD array.
    """
    A, C, W, V = (np.atleast_2d(np.asarray(x, dtype=np.float64)) for x in (A, C, W, V))
    prior = solve_discrete_are(A.T, C.T, W, V)
    gain = prior @ C.T @ np.linalg.inv(C @ prior @ C.T + V)
    posterior = prior - gain @ C @ prior
    return (posterior + posterior.T) / 2, gain


def steady_state_covariance(A, C, W, V) -> np.ndarray:
    """Posterior error covariance ``P_bar`` (l, l) of the steady-state Kalman filter
    (:func:`steady_state_filter`)."""
    return steady_state_filter(A, C, W, V)[0]


class CostTable:
    """``J[n, tau] = Tr(f_n^tau(P_bar_n))``, computed once, extended on demand.

    Parameters
    ----------
    plants : sequence of (A, C, W, V) tuples, one per sensor.
    tau_max : int
        Initial table length - 1; lookups beyond it double the table.

    Costs overflow to ``inf`` for very large AoI of unstable plants (rho**(2 tau) > 1e308):
    the honest value of a diverging estimator. :meth:`log_cost` keeps their logarithms, and
    :meth:`weights` the urgencies scaled to stay finite, for the rules that compare them.

    Thread-safe: growth runs under a lock and replaces ``table`` in one assignment, so a
    concurrent lookup reads either the old table or the grown one (the service shares one
    table between its worker threads).
    """

    def __init__(self, plants, tau_max: int = 256):
        self._A = [np.asarray(p[0], dtype=np.float64) for p in plants]
        self._W = [np.asarray(p[2], dtype=np.float64) for p in plants]
        self._last = [steady_state_covariance(*p) for p in plants]  # f^0 = P_bar
        self._lock = threading.Lock()
        self.p_bar = [x.copy() for x in self._last]
        self.table = np.array([[np.trace(x)] for x in self._last])  # (N, 1)
        self._log_table = None  # log J (N, T), built by log_cost on the first overflow
        self.extend(tau_max)

    @property
    def n_sensors(self) -> int:
        return self.table.shape[0]

    def covers(self, tau_max: int) -> bool:
        """Whether the table already holds tau = 0..tau_max (a lookup up to it never grows it)."""
        return tau_max < self.table.shape[1]

    def extend(self, tau_max: int) -> None:
        """Grow the table so that it holds tau = 0..tau_max."""
        with self._lock:
            have = self.table.shape[1] - 1
            if tau_max > have:
                self._grow(have, tau_max)

    def reserve(self, tau_max: int) -> None:
        """Make the table hold tau = 0..tau_max, at least doubling it when it must grow (so a
        slowly rising AoI costs a logarithmic number of growths)."""
        if not self.covers(tau_max):
            self.extend(max(tau_max, 2 * (self.table.shape[1] - 1)))

    def _grow(self, have: int, tau_max: int) -> None:
        new = np.empty((self.n_sensors, tau_max - have))
        # Plants of one state dimension are iterated together, one batched step per tau.
        dims = np.array([a.shape[0] for a in self._A])
        with np.errstate(over="ignore", invalid="ignore"):
            for dim in np.unique(dims):
                group = np.flatnonzero(dims == dim)
                A = np.stack([self._A[n] for n in group])
                W = np.stack([self._W[n] for n in group])
                X = np.stack([self._last[n] for n in group])
                At = A.transpose(0, 2, 1)
                for k in range(new.shape[1]):
                    X = A @ X @ At + W
                    new[group, k] = np.trace(X, axis1=1, axis2=2)
                for i, n in enumerate(group):
                    self._last[n] = X[i]
        self.table = np.concatenate([self.table, np.nan_to_num(new, nan=np.inf)], axis=1)

    def __call__(self, aoi) -> np.ndarray:
        """Per-sensor cost ``J_n(aoi_n)`` for ``aoi`` of shape (..., N), ints >= 0; (..., N).

        Raises ValueError naming ``aoi`` for a negative entry (numpy would silently read it
        from the end of the table).
        """
        aoi = np.asarray(aoi)
        if aoi.size and aoi.min() < 0:
            raise ValueError(f"aoi: must be >= 0, got {aoi.min()}")
        self.reserve(int(aoi.max(initial=0)))
        return self.table[np.arange(self.n_sensors), aoi]

    def expected_next(self, aoi, failure) -> np.ndarray:
        """Expected sum cost of the next slot, ``sum_n (1 - q_n) J_n(1) + q_n J_n(tau_n + 1)``.

        Parameters
        ----------
        aoi : (..., N) ints >= 0, the AoI of the slot being allocated.
        failure : (..., N) failure probability ``q_n`` of each sensor's packet (1 if silent).

        Returns
        -------
        (...,) float; ``inf`` where a sensor that may fail has an overflowed cost.
        """
        failure = np.asarray(failure, dtype=np.float64)
        aoi = np.asarray(aoi)
        n = self.n_sensors
        if aoi.shape != failure.shape or aoi.dtype.kind not in "iu" or aoi.shape[-1:] != (n,):
            j_fail = self(aoi + 1)  # broadcasting, or a shape that must raise
            # q J(tau + 1) with q = 0 is 0 even where the cost overflowed to inf.
            with np.errstate(over="ignore", invalid="ignore"):
                return ((1.0 - failure) * self.table[:, 1]
                        + np.where(failure > 0, failure * j_fail, 0.0)).sum(-1)
        if aoi.size and aoi.min() < 0:
            raise ValueError(f"aoi: must be >= 0, got {aoi.min()}")
        self.reserve(int(aoi.max(initial=0)) + 1)
        # One compiled pass with the arithmetic above (core.kernels.expected_cost), on the
        # table as read once (a concurrent growth replaces it whole).
        return kernels.expected_cost(self.table, kernels.c_array(aoi.reshape(-1, n), np.int64),
                                     kernels.c_array(failure.reshape(-1, n))
                                     ).reshape(aoi.shape[:-1])

    def urgency(self, aoi) -> np.ndarray:
        """(..., N) cost a delivery now avoids: ``J_n(tau_n + 1) - J_n(1)``."""
        return self(np.asarray(aoi) + 1) - self.table[:, 1]

    def weights(self, aoi) -> np.ndarray:
        """(..., N) the urgencies :meth:`urgency`, finite: rows where an urgency reaches
        :data:`HUGE_COST` (sums of them could overflow) are rescaled by ``1 / max_n urgency``
        in the log domain (so their largest is 1).

        For rules that depend only on the order and ratios of the urgencies (the greedy):
        rows without overflow are returned unchanged, bit for bit.
        """
        aoi = np.asarray(aoi)
        urgency = self.urgency(aoi)
        rows = ~(urgency < HUGE_COST).all(-1)
        if not rows.any():
            return urgency
        j_one = self.table[:, 1]
        log_j = self.log_cost(aoi[rows] + 1)
        with np.errstate(divide="ignore", invalid="ignore"):
            # log(J(tau+1) - J(1)) = log J(tau+1) + log(1 - J(1)/J(tau+1)); J(tau+1) >= J(1).
            log_u = log_j + np.log1p(-np.exp(np.log(j_one) - log_j))
        log_u = np.where(np.isnan(log_u), -np.inf, log_u)  # a zero-cost plant: weight 0
        out = urgency.copy()
        out[rows] = np.exp(log_u - log_u.max(-1, keepdims=True))
        return out

    def log_cost(self, aoi) -> np.ndarray:
        """Per-sensor ``log J_n(aoi_n)`` (..., N), finite however large the AoI.

        The recursion runs on ``X / Tr(X)`` with the scale kept as a logarithm, so nothing
        overflows; the table is built on first use and grows with :attr:`table`.
        """
        aoi = np.asarray(aoi)
        self(aoi)  # grows the table (and with it this one) to cover aoi
        with self._lock:
            length = self.table.shape[1]
            if self._log_table is None or self._log_table.shape[1] < length:
                self._log_table = self._log_costs(length)
        return self._log_table[np.arange(self.n_sensors), aoi]

    def _log_costs(self, length: int) -> np.ndarray:
        """(N, length) log J for tau = 0..length - 1, by the normalised recursion."""
        out = np.empty((self.n_sensors, length))
        dims = np.array([a.shape[0] for a in self._A])
        # A plant with P_bar = 0 and W = 0 costs 0 forever: its log is -inf (nan on the way).
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            self._log_groups(out, dims, length)
        return np.nan_to_num(out, nan=-np.inf)

    def _log_groups(self, out: np.ndarray, dims: np.ndarray, length: int) -> None:
        for dim in np.unique(dims):
            group = np.flatnonzero(dims == dim)
            A = np.stack([self._A[n] for n in group])
            W = np.stack([self._W[n] for n in group])
            X = np.stack([self.p_bar[n] for n in group])
            scale = np.trace(X, axis1=1, axis2=2)  # (G,)
            X, log_scale = X / scale[:, None, None], np.log(scale)
            out[group, 0] = log_scale
            At = A.transpose(0, 2, 1)
            for k in range(1, length):
                X = A @ X @ At + W * np.exp(-log_scale)[:, None, None]
                s = np.trace(X, axis1=1, axis2=2)
                X, log_scale = X / s[:, None, None], log_scale + np.log(s)
                out[group, k] = log_scale

    def floor(self) -> float:
        """Lower bound on the average sum cost of any policy: sum_n J_n(1) (AoI is >= 1)."""
        return float(self.table[:, 1].sum())

"""Plants and the remote estimation cost: steady-state local Kalman filter and Tr(f^tau(P_bar)).

Sensor n runs a Kalman filter in steady state with posterior covariance ``P_bar_n``. When the
remote estimator last heard from it ``tau`` slots ago, its error covariance is
``f_n^tau(P_bar_n)`` with ``f_n(X) = A_n X A_n^T + W_n`` and the cost is the trace of that.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_discrete_are


def steady_state_covariance(A, C, W, V) -> np.ndarray:
    """Posterior error covariance ``P_bar`` (l, l) of the steady-state Kalman filter.

    The prior ``P`` solves the filtering DARE
    ``P = A P A^T - A P C^T (C P C^T + V)^-1 C P A^T + W``; the posterior is
    ``P_bar = P - P C^T (C P C^T + V)^-1 C P``.

    Parameters
    ----------
    A : (l, l) array, C : (r, l) array, W : (l, l) PSD array, V : (r, r) PD array.
    """
    A, C, W, V = (np.atleast_2d(np.asarray(x, dtype=np.float64)) for x in (A, C, W, V))
    prior = solve_discrete_are(A.T, C.T, W, V)
    gain = prior @ C.T @ np.linalg.inv(C @ prior @ C.T + V)
    posterior = prior - gain @ C @ prior
    return (posterior + posterior.T) / 2


class CostTable:
    """``J[n, tau] = Tr(f_n^tau(P_bar_n))``, computed once, extended on demand.

    Parameters
    ----------
    plants : sequence of (A, C, W, V) tuples, one per sensor.
    tau_max : int
        Initial table length - 1; lookups beyond it double the table.

    Costs overflow to ``inf`` for very large AoI of unstable plants (rho**(2 tau) > 1e308):
    the honest value of a diverging estimator.
    """

    def __init__(self, plants, tau_max: int = 256):
        self._A = [np.asarray(p[0], dtype=np.float64) for p in plants]
        self._W = [np.asarray(p[2], dtype=np.float64) for p in plants]
        self._last = [steady_state_covariance(*p) for p in plants]  # f^0 = P_bar
        self.p_bar = [x.copy() for x in self._last]
        self.table = np.array([[np.trace(x)] for x in self._last])  # (N, 1)
        self.extend(tau_max)

    @property
    def n_sensors(self) -> int:
        return self.table.shape[0]

    def extend(self, tau_max: int) -> None:
        """Grow the table so that it holds tau = 0..tau_max."""
        have = self.table.shape[1] - 1
        if tau_max <= have:
            return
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
        """Per-sensor cost for AoI ``aoi`` of shape (..., N), ints >= 0; returns (..., N)."""
        aoi = np.asarray(aoi)
        top = int(aoi.max(initial=0))
        if top >= self.table.shape[1]:
            self.extend(max(top, 2 * (self.table.shape[1] - 1)))
        return self.table[np.arange(self.n_sensors), aoi]

    def floor(self) -> float:
        """Lower bound on the average sum cost of any policy: sum_n J_n(1) (AoI is >= 1)."""
        return float(self.table[:, 1].sum())

"""Stability conditions of the N-sensor-M-channel remote estimator (the paper's Proposition 1).

With ``rho_n`` the spectral radius of ``A_n`` and ``lambda_n = rho(Psi M_n)``:

- sufficient: ``max_n rho_n^2 * max_n lambda_n < 1`` - some stationary deterministic policy
  stabilises the estimator, in any of the three multiple-access schemes;
- necessary: ``max_n rho_n^2 lambda_n < 1`` - if it fails, no policy can.

Channel model (DESIGN): every (sensor, channel) pair is its own H-state Markov chain, so
sensor n's channel vector is the product chain with transition matrix
``M_n = kron(P_{n,0}, ..., P_{n,M-1})`` (state index = mixed radix over the M per-channel
levels, channel 0 most significant, the order of :func:`numpy.kron`).
``Psi = diag(psi_i)`` with ``psi_i = eps(max_m g(level_{i,m}) * p_max / noise)``: the failure
probability of the best single channel at full power.

``H^M`` states are far too many to enumerate at M = 25, so lambda_n is computed on the states
that matter. Gain levels are strictly increasing, so ``psi_i = eps_level[max_m level_{i,m}]``
and the states with ``psi_i > tol`` are exactly those whose levels are all ``<= L`` (L = the
highest level whose own eps exceeds tol). Setting the neglected ``psi_i <= tol`` to zero makes
their rows of ``Psi M_n`` zero, and the spectral radius of that matrix is the spectral radius
of its principal block on the kept states, ``diag(psi_S) kron(P_{n,m}[:L+1, :L+1])`` - again
Kronecker structured, so it is applied factor by factor without forming it. Because ``Psi M_n``
is entrywise non-negative, dropping the neglected psi can only lower lambda_n; the error is of
the order of ``tol`` (1e-12 by default).

Above :data:`MAX_STATES` kept states (``transition`` channels keep 4 levels: 4^M states, M > 8)
lambda_n is bounded instead, with the same rigour as the power iteration's stopping rule. For a
*product* vector ``x = kron(x_0, ..., x_{M-1})`` > 0 the Collatz-Wielandt ratios of
``B = diag(psi) kron(P_m)`` are ``(B x)_i / x_i = psi(max_m i_m) prod_m r_m(i_m)`` with
``r_m = (P_m x_m) / x_m``, so their min and max over all k^M states are found level by level in
O(M k) (the largest or smallest product with at least one channel at level L and none above):
``min_i <= lambda_n <= max_i``. The x_m tried are the Perron vectors of
``diag(psi^w) P_m`` for a few exponents w (Hoelder's ``min_m psi(i_m) <= prod_m psi(i_m)^{w_m}``
with weights summing to 1 gives the upper bound of each), and the best bounds are kept.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from pydantic import BaseModel, ConfigDict

from core.bler import block_error_rate

if TYPE_CHECKING:  # spec imports this module (generate keeps only stable systems)
    from core.spec import SystemSpec

DEFAULT_TOLERANCE = 1e-12
#: Largest number of kept channel states (per sensor) on which lambda_n is computed (one state
#: vector is 512 KiB at this size, and one Kronecker matvec costs M small GEMMs over it); above
#: it, lambda_n is bounded with product vectors (module docstring).
MAX_STATES = 2**16
#: At or below this many kept states lambda_n comes from dense eigenvalues.
DENSE_MAX_STATES = 512


class StabilityReport(BaseModel):
    """Proposition 1 evaluated for one system; JSON-serialisable (model cards, HTTP).

    Per-sensor lists have length N. ``lam_lower <= lambda_n <= lam_upper`` are the
    Collatz-Wielandt bounds of the power iteration (equal to ``lam`` for dense eigenvalues).
    ``sufficient_value`` uses the upper bounds and ``necessary_value`` the lower bounds, so a
    reported "sufficient holds" or "necessary fails" is certified even when the power iteration
    stopped before the bounds met (``converged`` false); when they met the two agree to rtol.
    """

    model_config = ConfigDict(frozen=True)

    rho: list[float]
    lam: list[float]
    lam_lower: list[float]
    lam_upper: list[float]
    psi_levels: list[float]
    sufficient_value: float
    sufficient: bool
    necessary_value: float
    necessary_per_sensor: list[float]
    necessary: bool
    method: str
    solver: str
    converged: bool
    iterations: list[int]
    tolerance: float
    states_kept: int
    n_sensors: int
    n_channels: int
    n_levels: int


@dataclass(frozen=True)
class ChannelLambdas:
    """lambda_n for every sensor, and how it was computed (see :func:`channel_lambdas`)."""

    lam: np.ndarray  # (N,) best value: eigenvalue, or the CW upper bound (power iteration, bounds)
    lower: np.ndarray  # (N,) Collatz-Wielandt lower bound
    upper: np.ndarray  # (N,) Collatz-Wielandt upper bound
    iterations: np.ndarray  # (N,) power iterations (0 for dense eigenvalues)
    converged: bool
    states_kept: int  # (L+1)^M
    exact: bool  # every state kept (L = H-1)
    solver: str


def level_error_probabilities(gain_levels, p_max_w: float, noise_w: float,
                              blocklength: int = 200, rate: float = 2.0) -> np.ndarray:
    """eps of one packet sent at full power on a channel at each gain level.

    Parameters
    ----------
    gain_levels : (H,) array_like
        Channel power gains, strictly increasing.
    p_max_w, noise_w : float
        Transmit power budget and noise power, watts.
    blocklength, rate : int, float
        Packet length (symbols) and code rate (bits per symbol).

    Returns
    -------
    (H,) numpy.ndarray
        ``eps(gain_h * p_max_w / noise_w)``; psi of a product state is this at its max level.
    """
    snr = np.asarray(gain_levels, dtype=np.float64) * (p_max_w / noise_w)
    return block_error_rate(snr, blocklength, rate)


def spectral_radii(matrices) -> np.ndarray:
    """Spectral radius of each square matrix in a sequence (shapes may differ): (N,) array."""
    return np.array([np.max(np.abs(np.linalg.eigvals(np.asarray(a, dtype=np.float64))))
                     for a in matrices])


def _group_factors(blocks, max_block: int = 32) -> list[np.ndarray]:
    """Merge runs of adjacent Kronecker factors into dense factors of size <= ``max_block``.

    ``kron(A, B, C, ...)`` is unchanged; the matvec then makes fewer passes over the state
    vector (it is memory-bound: a 2x2 factor does 2 flops per element per pass).
    """
    groups: list[np.ndarray] = []
    for b in blocks:
        if groups and groups[-1].shape[0] * b.shape[0] <= max_block:
            groups[-1] = np.kron(groups[-1], b)
        else:
            groups.append(np.asarray(b, dtype=np.float64))
    return groups


def _kron_matvec(factors, x: np.ndarray) -> np.ndarray:
    """``kron(factors[0], ..., factors[-1]) @ x`` without forming the Kronecker product.

    factors : sequence of square (k_a, k_a) arrays; x : (prod k_a,), mixed radix with factor 0
    most significant. Factor a acts on tensor axis a: view x as (left, k_a, right) and
    contract the middle axis with a batched matmul. This keeps the layout: transposing the
    state vector between factors would cost more than the arithmetic.
    """
    left = 1
    for b in factors:
        k = b.shape[0]
        x3 = x.reshape(left, k, -1)
        if x3.shape[2] == 1:  # last axis: one GEMM, (left, k) @ b^T
            x = (x3[:, :, 0] @ b.T).reshape(-1)
        else:
            x = np.matmul(b, x3).reshape(-1)
        left *= k
    return x


def _batched_kron(blocks: np.ndarray) -> np.ndarray:
    """(N, M, k, k) -> (N, k**M, k**M): ``np.kron`` of each sensor's M factors, vectorised."""
    n, m, k, _ = blocks.shape
    out = blocks[:, 0]
    for i in range(1, m):
        b = blocks[:, i]
        a = out.shape[1]
        # kron(A, B)[(i, p), (j, q)] = A[i, j] B[p, q]
        out = (out[:, :, None, :, None] * b[:, None, :, None, :]).reshape(n, a * k, a * k)
    return out


def _max_level_grid(k: int, m: int) -> np.ndarray:
    """(k**m,) int array: the highest level of each product state (mixed radix, C order)."""
    return functools.reduce(np.maximum.outer, [np.arange(k)] * m).reshape(-1)


def _power_iteration(blocks: np.ndarray, psi: np.ndarray, max_iter: int, rtol: float):
    """Perron root of ``B = diag(psi) kron(blocks)`` (non-negative) by shifted power iteration.

    The iterate stays strictly positive, so at every step the Collatz-Wielandt bounds
    ``min_i (Bx)_i / x_i <= rho(B) <= max_i (Bx)_i / x_i`` are rigorous; we stop when they
    agree to ``rtol`` (relative). Iterating with ``B + c I`` rather than B makes the matrix
    primitive (positive diagonal) whenever B is irreducible, so a periodic B (a channel that
    alternates deterministically) converges instead of oscillating. The shift c is the
    midpoint of the current bounds, so it tends to rho(B) itself: an eigenvalue mu then
    shrinks relative to the Perron root by |c + mu| / (c + rho) <= (rho + |mu|) / (2 rho) per
    step whatever the scale of B (a fixed +I would crawl at (1 + |mu|) / (1 + rho) ~ 1 when
    lambda_n is small, and the largest row sum can exceed rho by orders of magnitude on a
    product of many factors).

    Returns (upper, lower, iterations, converged).
    """
    factors = _group_factors(blocks)
    tiny = np.finfo(np.float64).tiny  # keeps x > 0 if a component decays (reducible B)
    x = np.ones(psi.size)
    lo = hi = 0.0
    for it in range(1, max_iter + 1):
        y = psi * _kron_matvec(factors, x)
        ratio = y / x
        lo, hi = float(ratio.min()), float(ratio.max())
        if hi - lo <= rtol * hi:  # also B = 0: hi = lo = 0
            return hi, lo, it, True
        x = y + (0.5 * (lo + hi)) * x
        x /= x.max()
        np.maximum(x, tiny, out=x)
    return hi, lo, max_iter, False


def _perron_vectors(mats: np.ndarray) -> np.ndarray:
    """(..., k, k) non-negative -> (..., k) their Perron vectors, entries >= the smallest
    normal float (a positive test vector for the Collatz-Wielandt bounds)."""
    values, vectors = np.linalg.eig(mats)
    top = np.argmax(values.real, axis=-1)[..., None, None]
    x = np.abs(np.take_along_axis(vectors, top, axis=-1)[..., 0].real)
    return np.maximum(x / x.max(-1, keepdims=True), np.finfo(np.float64).tiny)


def _exclusive_products(r: np.ndarray) -> np.ndarray:
    """(..., M, k) -> (..., M, k): for each m, the product over the other channels m' != m."""
    ones = np.ones_like(r[..., :1, :])
    before = np.cumprod(np.concatenate([ones, r[..., :-1, :]], -2), -2)
    after = np.cumprod(np.concatenate([ones, r[..., :0:-1, :]], -2), -2)[..., ::-1, :]
    return before * after


def product_bounds(blocks, psi) -> tuple[np.ndarray, np.ndarray]:
    """Bounds ``lower <= rho(diag(psi(max level)) kron(blocks[n])) <= upper`` per sensor, from
    the Collatz-Wielandt ratios of product vectors (module docstring), in O(N M^2 k^3).

    Parameters
    ----------
    blocks : (N, M, k, k) array_like
        Non-negative per-channel blocks (the kept levels' transition probabilities).
    psi : (k,) array_like
        psi of a product state whose highest level is L, for L = 0..k-1.

    Returns
    -------
    (lower (N,), upper (N,))
        Equal to rho for M = 1 (the Perron vector itself is tried).
    """
    blocks = np.asarray(blocks, dtype=np.float64)
    psi = np.asarray(psi, dtype=np.float64)
    m = blocks.shape[1]
    # exponents w (C, M): Hoelder's equal weights, each channel alone, psi on every channel
    weights = np.concatenate([np.full((1, m), 1.0 / m), np.eye(m), np.ones((1, m))])
    tilted = psi[:, None] ** weights[:, None, :, None, None] * blocks  # (C, N, M, k, k)
    x = _perron_vectors(tilted)  # (C, N, M, k)
    r = np.einsum("nmab,cnmb->cnma", blocks, x) / x
    bounds = []
    for reduce, accumulate, best in ((np.min, np.minimum, np.max), (np.max, np.maximum, np.min)):
        running = accumulate.accumulate(r, axis=-1)  # (C, N, M, k): extreme over levels <= L
        # at least one channel at level L, the others at levels <= L
        at_level = reduce(r * _exclusive_products(running), axis=-2)  # (C, N, k)
        bounds.append(best(reduce(psi * at_level, axis=-1), axis=0))  # (N,)
    return bounds[0], bounds[1]


def channel_lambdas(transitions, psi_levels, *, tol: float = DEFAULT_TOLERANCE,
                    max_states: int = MAX_STATES, dense_max_states: int = DENSE_MAX_STATES,
                    max_iter: int = 10_000, rtol: float = 1e-12) -> ChannelLambdas:
    """``lambda_n = rho(Psi M_n)`` for every sensor, on the states with ``psi > tol``.

    Parameters
    ----------
    transitions : (N, M, H, H) array_like
        Row-stochastic per-(sensor, channel) transition matrices.
    psi_levels : (H,) array_like
        eps at full power for each gain level (:func:`level_error_probabilities`).
    tol : float
        States whose psi is ``<= tol`` are neglected (their psi set to 0).
    max_states : int
        Above this many kept product states per sensor, lambda_n is bounded
        (:func:`product_bounds`; ``lam`` is then the upper bound).
    dense_max_states : int
        Up to this many kept states use dense ``numpy.linalg.eigvals``; above, power iteration.
    max_iter, rtol : int, float
        Power iteration stops when the CW bounds agree to ``rtol`` or after ``max_iter`` steps.

    Returns
    -------
    ChannelLambdas
    """
    t = np.asarray(transitions, dtype=np.float64)
    psi_levels = np.asarray(psi_levels, dtype=np.float64)
    n, m, h, _ = t.shape
    above = np.flatnonzero(psi_levels > tol)
    if above.size == 0:  # every state has psi <= tol: all rows of Psi M neglected
        zeros = np.zeros(n)
        return ChannelLambdas(zeros, zeros, zeros, np.zeros(n, dtype=np.int64), True, 0,
                              False, "none (no state has psi > tol)")
    # Highest kept level. eps is decreasing in the gain, so the kept levels are 0..L; taking
    # the max also stays correct if they were not: dropped states then have psi <= tol anyway.
    k = int(above[-1]) + 1
    states = k**m  # Python int: no overflow at M = 25
    blocks = t[:, :, :k, :k]  # (N, M, k, k): leading blocks of each per-channel matrix
    if states > max_states:
        low, up = product_bounds(blocks, psi_levels[:k])
        return ChannelLambdas(up.copy(), low, up, np.zeros(n, dtype=np.int64), True, states,
                              False, f"Collatz-Wielandt bounds with product vectors ({k}^{m} = "
                                     f"{states:.3g} states, above {max_states})")
    psi = psi_levels[_max_level_grid(k, m)]  # (k**M,)
    exact = k == h
    if states <= dense_max_states:
        mats = psi[None, :, None] * _batched_kron(blocks)
        lam = np.max(np.abs(np.linalg.eigvals(mats)), axis=-1)
        return ChannelLambdas(lam, lam.copy(), lam.copy(), np.zeros(n, dtype=np.int64), True,
                              states, exact, f"dense eigenvalues of the {states}x{states} matrix")
    up, low, its, conv = np.empty(n), np.empty(n), np.empty(n, dtype=np.int64), []
    for i in range(n):
        up[i], low[i], its[i], c = _power_iteration(blocks[i], psi, max_iter, rtol)
        conv.append(c)
    solver = (f"power iteration with a Kronecker matvec on (B + cI), stopped when the "
              f"Collatz-Wielandt bounds agreed to {rtol:g}")
    if not all(conv):
        bad = [i for i, c in enumerate(conv) if not c]
        solver += f"; NOT converged after {max_iter} iterations for sensors {bad} (lam = upper bound)"
    return ChannelLambdas(up.copy(), low, up, its, all(conv), states, exact, solver)


def stability_report(spec: SystemSpec, tol: float = DEFAULT_TOLERANCE, *,
                     max_states: int = MAX_STATES, dense_max_states: int = DENSE_MAX_STATES,
                     max_iter: int = 10_000, rtol: float = 1e-12) -> StabilityReport:
    """Evaluate Proposition 1 for a system spec.

    Parameters
    ----------
    spec : core.spec.SystemSpec
    tol : float
        Channel states with ``psi <= tol`` are neglected when computing lambda_n.
    max_states, dense_max_states, max_iter, rtol
        See :func:`channel_lambdas`.

    Returns
    -------
    StabilityReport
        ``method`` is ``"exact"`` when every product state was kept, otherwise
        ``"restricted to K states with psi > tol"`` (and ``"bounded"`` above ``max_states``:
        ``lam`` is then the upper bound); ``solver`` says how rho was computed.
    """
    radio = spec.radio
    psi_levels = level_error_probabilities(spec.gain_levels_array, radio.p_max_w, radio.noise_w,
                                           radio.blocklength, radio.rate)
    res = channel_lambdas(spec.transitions_array, psi_levels, tol=tol, max_states=max_states,
                          dense_max_states=dense_max_states, max_iter=max_iter, rtol=rtol)
    rho = spectral_radii(a for a, _, _, _ in spec.plant_matrices())
    rho2 = rho**2
    sufficient_value = float(rho2.max() * res.upper.max())
    necessary = rho2 * res.lower
    if res.exact:
        method = "exact"
    else:
        method = f"restricted to {res.states_kept:.6g} states with psi > {tol:g}"
    if res.states_kept > max_states:
        method += "; bounded (lambda_n is the upper bound)"
    return StabilityReport(
        rho=rho.tolist(), lam=res.lam.tolist(), lam_lower=res.lower.tolist(),
        lam_upper=res.upper.tolist(), psi_levels=psi_levels.tolist(),
        sufficient_value=sufficient_value, sufficient=sufficient_value < 1.0,
        necessary_value=float(necessary.max()), necessary_per_sensor=necessary.tolist(),
        necessary=bool(necessary.max() < 1.0), method=method, solver=res.solver,
        converged=res.converged, iterations=res.iterations.tolist(), tolerance=tol,
        states_kept=res.states_kept, n_sensors=spec.n_sensors, n_channels=spec.n_channels,
        n_levels=spec.n_levels)


def format_report(report: StabilityReport) -> str:
    """A readable multi-line table of a :class:`StabilityReport` for a terminal."""
    r = report
    lines = [
        f"Stability (Proposition 1): N = {r.n_sensors} sensors, M = {r.n_channels} channels, "
        f"H = {r.n_levels} gain levels",
        f"lambda_n: {r.method}",
        f"          {r.solver}",
        "psi per level (full power): " + " ".join(f"{p:.3g}" for p in r.psi_levels),
        "",
        f"{'sensor':>6}  {'rho_n':>9}  {'rho_n^2':>9}  {'lambda_n':>11}  {'rho_n^2 lambda_n':>16}",
    ]
    for i, (rho, lam, nec) in enumerate(zip(r.rho, r.lam, r.necessary_per_sensor)):
        lines.append(f"{i:>6}  {rho:>9.5f}  {rho * rho:>9.5f}  {lam:>11.4e}  {nec:>16.4e}")
    suf = ("holds: a stabilising policy exists" if r.sufficient
           else "fails: no stabilising policy is guaranteed")
    nec = ("holds" if r.necessary else "fails: no policy can stabilise this system")
    lines += [
        "",
        f"sufficient  max rho^2 * max lambda = {r.sufficient_value:.6g} "
        f"{'<' if r.sufficient else '>='} 1  ({suf})",
        f"necessary   max rho^2 lambda       = {r.necessary_value:.6g} "
        f"{'<' if r.necessary else '>='} 1  ({nec})",
    ]
    if not r.converged:
        lines.append("warning: the power iteration did not converge for some sensors; "
                     "lambda_n is given as its Collatz-Wielandt upper bound")
    return "\n".join(lines)

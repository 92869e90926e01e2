"""The system spec (DESIGN, "The system spec"): radio, Markov channels and plants, as JSON.

A spec is the complete description of one remote estimation system::

    {"radio": {"p_max_dbm": 23, "noise_dbm": -60, "blocklength": 200, "rate": 2.0},
     "channel": {"gain_levels": [1e-8, ..., 1e-1], "transitions": [N][M][H][H]},
     "plants": [{"A": [[...]], "C": [[...]], "W": [[...]], "V": [[...]]}, ...]}

N = len(plants), M = len(transitions[0]), H = len(gain_levels). Validation rejects anything
else. Every validation message starts with the dotted path of the offending field, e.g.
``plants.3.A: must be square, got 2x3`` (the error's ``loc`` is the same path), so a CLI or an
HTTP 4xx can show it as is. Models are frozen: the cached numpy views can never go stale
through attribute assignment (the nested lists are plain lists - do not mutate them).

:func:`generate` draws random systems as in the paper's experiments (Table II, Leong et al.
2020) and keeps only those meeting the sufficient stability condition of Proposition 1.
"""

from __future__ import annotations

import os
from functools import cached_property
from pathlib import Path
from typing import Annotated

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from pydantic_core import PydanticCustomError

from core import stability
from core.files import atomic_write_bytes
from core.plant import steady_state_covariance

#: Table II: channel power gain levels 1e-8, 1e-7, ..., 1e-1 (H = 8).
DEFAULT_GAIN_LEVELS: tuple[float, ...] = (1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1)

#: DESIGN, "Channel families": H = 8 levels log-spaced over one decade [1e-8, 1e-7]. With
#: Table II's radio the SNR at p_max is 2 ... 20 and eps is 1.0, 0.80, 0.0026, then ~0.
TRANSITION_GAIN_LEVELS: tuple[float, ...] = tuple(float(g) for g in np.logspace(-8, -7, 8))

#: The named channel families ``generate(..., gain_levels=NAME)`` accepts.
GAIN_LEVEL_PRESETS: dict[str, tuple[float, ...]] = {
    "paper": DEFAULT_GAIN_LEVELS,
    "transition": TRANSITION_GAIN_LEVELS,
}


def gain_levels_preset(name: str) -> tuple[float, ...]:
    """The gain levels of the channel family ``name`` (a key of :data:`GAIN_LEVEL_PRESETS`)."""
    try:
        return GAIN_LEVEL_PRESETS[name]
    except (KeyError, TypeError):
        names = ", ".join(repr(k) for k in GAIN_LEVEL_PRESETS)
        raise ValueError(f"gain_levels: must be one of {names} or a sequence of gains, "
                         f"got {name!r}") from None

#: Physical bounds of the spec's numbers (and of a request's channel gains): beyond them a
#: number is a typo or an attack, and the arithmetic of the decoders leaves float64.
MIN_GAIN, MAX_GAIN = 1e-30, 1e30  # channel power gains (linear)
P_MAX_DBM_RANGE = (-60.0, 60.0)  # 1 nW ... 1 kW
NOISE_DBM_RANGE = (-200.0, 30.0)
MAX_BLOCKLENGTH = 10**6  # symbols
MAX_RATE = 64.0  # bits per symbol
MAX_ENTRY = 1e6  # |entry| of a plant matrix

Entry = Annotated[float, Field(ge=-MAX_ENTRY, le=MAX_ENTRY)]
Matrix = list[list[Entry]]

#: Rows of a transition matrix must sum to 1 within this.
ROW_SUM_TOLERANCE = 1e-6
# Relative tolerances of the matrix checks (rounding in user-written JSON is fine).
_SYMMETRY_RTOL = 1e-9
_EIG_RTOL = 1e-10
_PBH_RTOL = 1e-7  # sqrt(machine eps)-ish: eigenvalues of defective A are that inaccurate


def _spec_error(path: str, detail: str) -> PydanticCustomError:
    """A validation error for the sub-field ``path`` (dotted, relative to the model raising)."""
    return PydanticCustomError("invalid_spec", "{path}: {detail}",
                               {"path": path, "sub": path, "detail": detail})


def _dotted(loc) -> str:
    return ".".join(str(p) for p in loc)


class _SpecModel(BaseModel):
    """Base: frozen, no unknown keys, no NaN/inf, messages prefixed by their dotted path."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    @model_validator(mode="wrap")
    @classmethod
    def _validate(cls, data, handler):
        # Field-level errors come from pydantic with their loc; the model's own checks
        # (_check) raise invalid_spec errors whose sub-path is in ctx["sub"]. Both are turned
        # into errors whose loc is the full path and whose message starts with it, so that
        # str(err), err.errors()[i]["msg"] and one-line CLI messages all name the field.
        # Running _check here (not as an "after" validator) keeps it inside this wrapper.
        # Nested models re-raise ValidationError, which pydantic prefixes with the outer loc;
        # the rewrite is idempotent (sub is emptied), so every level can do it.
        try:
            obj = handler(data)
            if obj is not data:  # an instance passed in was checked when it was built
                obj._check()
            return obj
        except PydanticCustomError as exc:
            if exc.type != "invalid_spec":
                raise
            raise ValidationError.from_exception_data(cls.__name__, [_line_error(
                (), exc.context or {}, exc.type, exc.message(), data)]) from None
        except ValidationError as err:
            raise ValidationError.from_exception_data(err.title, [
                _line_error(tuple(e["loc"]), e.get("ctx") or {}, e["type"], e["msg"],
                            e.get("input")) for e in err.errors()]) from None

    def _check(self) -> None:
        """Cross-field checks of a subclass; raise :func:`_spec_error` on failure."""


def _line_error(loc: tuple, ctx: dict, kind: str, msg: str, value) -> dict:
    """One pydantic line error with the full path in loc and at the start of the message."""
    if kind == "invalid_spec":
        sub = ctx.get("sub", "")
        loc += tuple(int(p) if p.isdigit() else p for p in sub.split(".") if p)
        detail = ctx["detail"]
    elif kind == "finite_number":
        detail = f"must be a finite number, got {value!r}"
    else:
        detail = msg
    path = _dotted(loc)
    return {"type": PydanticCustomError("invalid_spec", "{path}: {detail}" if path else "{detail}",
                                        {"path": path, "sub": "", "detail": detail}),
            "loc": loc, "input": value}


def error_summary(err: ValidationError) -> str:
    """One line for a spec ValidationError: the first message (with its path) and a count."""
    errors = err.errors()
    if not errors:
        return str(err)
    first = errors[0]
    msg, path = first["msg"], _dotted(first["loc"])
    if path and not msg.startswith(path):
        msg = f"{path}: {msg}"
    if len(errors) > 1:
        msg += f" (and {len(errors) - 1} more error{'s' if len(errors) > 2 else ''})"
    return msg


# ---------------------------------------------------------------------------------- radio


def _dbm_to_w(dbm: float) -> float:
    return 10.0 ** ((dbm - 30.0) / 10.0)


class Radio(_SpecModel):
    """Transmitter and code: Table II defaults.

    Attributes
    ----------
    p_max_dbm : float
        Transmit power budget per sensor, dBm, in :data:`P_MAX_DBM_RANGE`.
    noise_dbm : float
        Background noise power sigma^2, dBm, in :data:`NOISE_DBM_RANGE`.
    blocklength : int
        Packet length l, symbols, 1 ... :data:`MAX_BLOCKLENGTH`.
    rate : float
        Code rate b/l, bits per symbol, in (0, :data:`MAX_RATE`].
    """

    p_max_dbm: float = Field(23.0, ge=P_MAX_DBM_RANGE[0], le=P_MAX_DBM_RANGE[1])
    noise_dbm: float = Field(-60.0, ge=NOISE_DBM_RANGE[0], le=NOISE_DBM_RANGE[1])
    blocklength: int = Field(200, gt=0, le=MAX_BLOCKLENGTH)
    rate: float = Field(2.0, gt=0, le=MAX_RATE)

    @property
    def p_max_w(self) -> float:
        """Transmit power budget, watts."""
        return _dbm_to_w(self.p_max_dbm)

    @property
    def noise_w(self) -> float:
        """Noise power, watts."""
        return _dbm_to_w(self.noise_dbm)


# -------------------------------------------------------------------------------- channel


def _check_gain_levels(gains, path: str = "gain_levels") -> np.ndarray:
    """(H,) array of strictly increasing positive finite power gains, or an invalid_spec error."""
    g = np.asarray(gains, dtype=np.float64)
    if g.ndim != 1 or g.size == 0:
        raise _spec_error(path, "must be a non-empty list of power gains")
    if not np.all(np.isfinite(g)):
        raise _spec_error(path, "must be finite numbers")
    if np.any(g <= 0):
        i = int(np.flatnonzero(g <= 0)[0])
        raise _spec_error(f"{path}.{i}", f"power gains must be positive, got {float(g[i])!r}")
    outside = (g < MIN_GAIN) | (g > MAX_GAIN)
    if np.any(outside):
        i = int(np.flatnonzero(outside)[0])
        raise _spec_error(f"{path}.{i}", f"power gains must be in [{MIN_GAIN:g}, {MAX_GAIN:g}], "
                                         f"got {float(g[i])!r}")
    steps = np.diff(g)
    if np.any(steps <= 0):
        i = int(np.flatnonzero(steps <= 0)[0]) + 1
        raise _spec_error(f"{path}.{i}", f"gain levels must be strictly increasing, got "
                                         f"{float(g[i])!r} after {float(g[i - 1])!r}")
    return g


def _shape(mat) -> str:
    """'r x c' of a list of lists, or a description of why it is not a matrix."""
    if len(mat) == 0:
        return "an empty list"
    widths = {len(row) for row in mat}
    return f"{len(mat)}x{widths.pop()}" if len(widths) == 1 else "a ragged list of rows"


class Channel(_SpecModel):
    """Gain levels and the per-(sensor, channel) Markov transition matrices.

    Attributes
    ----------
    gain_levels : list of H floats
        Channel *power* gains, strictly increasing, in [MIN_GAIN, MAX_GAIN] (Table II:
        1e-8 ... 1e-1).
    transitions : [N][M][H][H] nested lists
        ``transitions[n][m][i][j] = Pr[level j at t+1 | level i at t]`` for sensor n on
        channel m; every row non-negative and summing to 1 within 1e-6.
    """

    gain_levels: list[float]
    transitions: list[list[list[list[float]]]]

    def _check(self) -> None:
        _check_gain_levels(self.gain_levels)
        t, h = self.transitions, len(self.gain_levels)
        if len(t) == 0:
            raise _spec_error("transitions", "must have one entry per sensor, got none")
        m = len(t[0])
        if m == 0:
            raise _spec_error("transitions.0", "must have at least one channel (M >= 1)")
        for n, per_sensor in enumerate(t):
            if len(per_sensor) != m:
                raise _spec_error(f"transitions.{n}", f"has {len(per_sensor)} channels but "
                                                      f"transitions.0 has {m}: M must be the "
                                                      "same for every sensor")
            for c, mat in enumerate(per_sensor):
                if len(mat) != h or any(len(row) != h for row in mat):
                    raise _spec_error(f"transitions.{n}.{c}",
                                      f"must be {h}x{h} (H = len(gain_levels) = {h}), "
                                      f"got {_shape(mat)}")
        p = np.asarray(t, dtype=np.float64)  # (N, M, H, H), rectangular by now
        if np.any(p < 0):
            n, c, i, j = np.argwhere(p < 0)[0]
            raise _spec_error(f"transitions.{n}.{c}.{i}.{j}",
                              f"negative probability {float(p[n, c, i, j])!r}")
        sums = p.sum(axis=-1)
        bad = np.abs(sums - 1.0) > ROW_SUM_TOLERANCE
        if np.any(bad):
            n, c, i = np.argwhere(bad)[0]
            raise _spec_error(f"transitions.{n}.{c}.{i}",
                              f"row sums to {sums[n, c, i]:.9g}, must sum to 1 "
                              f"(within {ROW_SUM_TOLERANCE:g})")


# --------------------------------------------------------------------------------- plants


def _matrix(rows, name: str) -> np.ndarray:
    """Rectangular non-empty list of lists -> (r, c) float64 array, or an invalid_spec error."""
    if len(rows) == 0 or len(rows[0]) == 0:
        raise _spec_error(name, "must be a non-empty matrix (list of rows)")
    if any(len(r) != len(rows[0]) for r in rows):
        raise _spec_error(name, "must be a matrix, got a ragged list of rows")
    return np.asarray(rows, dtype=np.float64)


def _check_symmetric(x: np.ndarray, name: str, definite: bool) -> None:
    """Symmetric PSD (``definite=False``) or PD (``True``) within relative tolerances."""
    scale = max(float(np.abs(x).max()), np.finfo(np.float64).tiny)
    if np.abs(x - x.T).max() > _SYMMETRY_RTOL * scale:
        raise _spec_error(name, "must be symmetric")
    eig = np.linalg.eigvalsh((x + x.T) / 2)
    top = float(np.abs(eig).max())
    if definite and eig[0] <= _EIG_RTOL * top:
        raise _spec_error(name, f"must be positive definite, smallest eigenvalue {eig[0]:.3g}")
    if not definite and eig[0] < -_EIG_RTOL * top:
        raise _spec_error(name, f"must be positive semidefinite, smallest eigenvalue "
                                f"{eig[0]:.3g}")


def _unobservable_unstable_mode(a: np.ndarray, c: np.ndarray):
    """PBH test: an eigenvalue of A with |lambda| >= 1 where rank [lambda I - A; C] < l, or None.

    (A, C) is detectable iff there is none: every mode that does not decay is seen by C.
    """
    l = a.shape[0]
    scale = max(1.0, float(np.linalg.norm(np.vstack([a, c]), 2)))
    for lam in np.linalg.eigvals(a):
        if abs(lam) < 1.0 - 1e-12:
            continue
        pbh = np.vstack([lam * np.eye(l) - a, c.astype(np.complex128)])
        if np.linalg.svd(pbh, compute_uv=False)[-1] <= _PBH_RTOL * scale:
            return lam
    return None


class Plant(_SpecModel):
    """One LTI plant ``x+ = A x + w``, ``y = C x + v``, w ~ N(0, W), v ~ N(0, V).

    Attributes
    ----------
    A : (l, l) nested list
        State transition matrix.
    C : (r, l) nested list
        Measurement matrix.
    W : (l, l) nested list
        Process noise covariance, symmetric positive semidefinite.
    V : (r, r) nested list
        Measurement noise covariance, symmetric positive definite.

    Every entry is at most :data:`MAX_ENTRY` in magnitude. (A, C) must be detectable, and the
    steady-state Kalman filter must exist (the DARE that
    :func:`core.plant.steady_state_covariance` solves must have a stabilising solution).
    """

    A: Matrix
    C: Matrix
    W: Matrix
    V: Matrix

    def _check(self) -> None:
        a, c, w, v = (_matrix(getattr(self, k), k) for k in "ACWV")
        if a.shape[0] != a.shape[1]:
            raise _spec_error("A", f"must be square, got {a.shape[0]}x{a.shape[1]}")
        l = a.shape[0]
        if c.shape[1] != l:
            raise _spec_error("C", f"must have {l} columns (A is {l}x{l}), got "
                                   f"{c.shape[0]}x{c.shape[1]}")
        r = c.shape[0]
        if w.shape != (l, l):
            raise _spec_error("W", f"must be {l}x{l} like A, got {w.shape[0]}x{w.shape[1]}")
        if v.shape != (r, r):
            raise _spec_error("V", f"must be {r}x{r} (C has {r} rows), got "
                                   f"{v.shape[0]}x{v.shape[1]}")
        _check_symmetric(w, "W", definite=False)
        _check_symmetric(v, "V", definite=True)
        lam = _unobservable_unstable_mode(a, c)
        if lam is not None:
            shown = f"{lam.real:.4g}" if abs(lam.imag) <= 1e-12 * abs(lam) else f"{lam:.4g}"
            raise _spec_error("C", f"(A, C) is not detectable: the mode of A at eigenvalue "
                                   f"{shown} (|lambda| >= 1) is unobservable")
        # Detectability is not enough for the DARE when W leaves a unit-circle mode unexcited;
        # the cost table needs P_bar, so fail here rather than in the simulator.
        try:
            p_bar = steady_state_covariance(a, c, w, v)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise _spec_error("W", f"the steady-state Kalman filter does not exist ({exc}); "
                                   "(A, W^1/2) must be stabilisable on the unit circle") from None
        if not np.all(np.isfinite(p_bar)):
            raise _spec_error("W", "the steady-state Kalman filter covariance is not finite")


# ----------------------------------------------------------------------------- the system


class SystemSpec(_SpecModel):
    """A whole remote estimation system: N sensors (plants), M channels, H gain levels.

    Attributes
    ----------
    radio : Radio
    channel : Channel
        ``channel.transitions`` has one entry per plant.
    plants : list of Plant, N >= 1
    """

    radio: Radio = Radio()
    channel: Channel
    plants: list[Plant] = Field(min_length=1)

    def _check(self) -> None:
        n, n_t = len(self.plants), len(self.channel.transitions)
        if n_t != n:
            raise _spec_error("channel.transitions",
                              f"has {n_t} sensor entr{'y' if n_t == 1 else 'ies'} but there "
                              f"{'is' if n == 1 else 'are'} {n} plant{'s' * (n != 1)} "
                              "(need one [M][H][H] entry per plant)")

    # sizes ----------------------------------------------------------------------------
    @property
    def n_sensors(self) -> int:
        """N, the number of sensors (plants)."""
        return len(self.plants)

    @property
    def n_channels(self) -> int:
        """M, the number of frequency channels."""
        return len(self.channel.transitions[0])

    @property
    def n_levels(self) -> int:
        """H, the number of channel gain levels."""
        return len(self.channel.gain_levels)

    # cached read-only numpy views (safe: the model is frozen) --------------------------
    @cached_property
    def gain_levels_array(self) -> np.ndarray:
        """(H,) float64 power gains, read-only."""
        return _readonly(np.array(self.channel.gain_levels, dtype=np.float64))

    @cached_property
    def transitions_array(self) -> np.ndarray:
        """(N, M, H, H) float64 row-stochastic transition matrices, read-only."""
        return _readonly(np.array(self.channel.transitions, dtype=np.float64))

    @cached_property
    def plant_arrays(self) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], ...]:
        """Per plant (A (l,l), C (r,l), W (l,l), V (r,r)) float64 arrays, read-only."""
        return tuple(tuple(_readonly(np.array(getattr(p, k), dtype=np.float64)) for k in "ACWV")
                     for p in self.plants)

    def plant_matrices(self) -> list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
        """List of N (A, C, W, V) tuples of read-only float64 arrays (for core.plant)."""
        return list(self.plant_arrays)

    def model_copy(self, *, update=None, deep: bool = False):
        """As BaseModel.model_copy, without carrying the cached arrays over (update= would
        otherwise leave them describing the original)."""
        new = super().model_copy(update=update, deep=deep)
        for key in ("gain_levels_array", "transitions_array", "plant_arrays"):
            new.__dict__.pop(key, None)
        return new

    # JSON -----------------------------------------------------------------------------
    def to_json(self, indent: int | None = None) -> str:
        """The spec as JSON text (floats round-trip exactly)."""
        return self.model_dump_json(indent=indent)

    @classmethod
    def from_json(cls, text: str | bytes) -> SystemSpec:
        """Parse and validate JSON text; raises pydantic.ValidationError naming the field."""
        return cls.model_validate_json(text)

    @classmethod
    def load(cls, path: str | os.PathLike) -> SystemSpec:
        """Read and validate a spec file (OSError if unreadable, ValidationError if invalid)."""
        return cls.from_json(Path(path).read_bytes())

    def save(self, path: str | os.PathLike) -> None:
        """Write the spec to ``path`` atomically (readers never see a half-written spec)."""
        atomic_write_bytes(path, (self.to_json() + "\n").encode())


def _readonly(x: np.ndarray) -> np.ndarray:
    x.flags.writeable = False
    return x


def load_spec(path: str | os.PathLike) -> SystemSpec:
    """Alias of :meth:`SystemSpec.load`."""
    return SystemSpec.load(path)


# ------------------------------------------------------------------------------ generator


def generate(n_sensors: int, n_channels: int, seed, *,
             gain_levels=DEFAULT_GAIN_LEVELS, radio: Radio | None = None,
             rho_range: tuple[float, float] = (1.0, 1.3), state_dim: int = 2,
             max_tries: int = 1000) -> SystemSpec:
    """Draw a random system as in the paper's experiments, kept only if provably stabilisable.

    Plants as in Leong et al. 2020: ``A`` has standard normal entries, rescaled so that its
    spectral radius is uniform on ``rho_range``; ``C = W = V = I`` (``state_dim`` square).
    Each (sensor, channel) transition row is drawn from a flat Dirichlet. The whole system is
    redrawn until it meets the sufficient condition of Proposition 1
    (``max rho^2 * max lambda < 1``).

    Parameters
    ----------
    n_sensors, n_channels : int
        N >= 1 and M >= 1.
    seed : int or numpy SeedSequence
        Seeds ``np.random.default_rng``; the result is a deterministic function of it and of
        the other arguments. The global RNG is never used.
    gain_levels : str or sequence of float
        A channel family named in :data:`GAIN_LEVEL_PRESETS` (``"paper"``: Table II's
        1e-8 ... 1e-1, the default; ``"transition"``: 8 levels over [1e-8, 1e-7]), or H power
        gain levels, strictly increasing.
    radio : Radio, optional
        Default Table II: 23 dBm, -60 dBm, blocklength 200, rate 2.
    rho_range : (float, float)
        Spectral radii of A are drawn uniformly from ``[low, high)``.
    state_dim : int
        l, the plant state dimension.
    max_tries : int
        Give up (ValueError) after this many systems failed the sufficient condition.

    Returns
    -------
    SystemSpec
    """
    if n_sensors < 1 or n_channels < 1:
        raise ValueError(f"need n_sensors >= 1 and n_channels >= 1, got {n_sensors}, "
                         f"{n_channels}")
    if state_dim < 1:
        raise ValueError(f"state_dim must be >= 1, got {state_dim}")
    if max_tries < 1:
        raise ValueError(f"max_tries must be >= 1, got {max_tries}")
    lo, hi = (float(x) for x in rho_range)
    if not (np.isfinite(lo) and np.isfinite(hi) and 0.0 < lo <= hi):
        raise ValueError(f"rho_range must satisfy 0 < low <= high, got {rho_range}")
    radio = Radio() if radio is None else radio
    if isinstance(gain_levels, str):
        gain_levels = gain_levels_preset(gain_levels)
    gains = _check_gain_levels(gain_levels, "gain_levels")  # PydanticCustomError is a ValueError
    h, l = gains.size, state_dim
    psi = stability.level_error_probabilities(gains, radio.p_max_w, radio.noise_w,
                                              radio.blocklength, radio.rate)
    rng = np.random.default_rng(seed)
    best = np.inf
    for _ in range(max_tries):
        a = rng.standard_normal((n_sensors, l, l))
        radius = np.max(np.abs(np.linalg.eigvals(a)), axis=-1)  # (N,), > 0 almost surely
        if np.any(radius == 0):
            continue
        target = rng.uniform(lo, hi, size=n_sensors)
        a *= (target / radius)[:, None, None]
        trans = rng.dirichlet(np.ones(h), size=(n_sensors, n_channels, h))  # (N, M, H, H)
        lam = stability.channel_lambdas(trans, psi).upper
        value = float(np.max(stability.spectral_radii(a)) ** 2 * lam.max())
        best = min(best, value)
        if value < 1.0:
            eye = np.eye(l).tolist()
            return SystemSpec(
                radio=radio,
                channel=Channel(gain_levels=gains.tolist(), transitions=trans.tolist()),
                plants=[Plant(A=ai.tolist(), C=eye, W=eye, V=eye) for ai in a])
    raise ValueError(
        f"no system with N = {n_sensors}, M = {n_channels} met the sufficient stability "
        f"condition in {max_tries} tries (best max rho^2 * max lambda = {best:.4g}); lower "
        "rho_range, raise p_max or use better channels")

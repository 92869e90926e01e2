"""rerun side of the client: what is logged, how it is batched, and the default blueprint.

Entities are named metric first (rerun 0.41 blueprint filters like ``$origin/*/aoi`` match
nothing; ``/**`` suffixes work). ``p`` is a policy label (``actor``, then the
baselines), ``n`` a sensor index. The comparison entities hold one series per policy, in the
order of the run with the actor first, because the viewer lists the series of one entity in
that order but sorts separate entities by path (alphabetically):

==============================  ==================================================================
``/league``                     markdown standings (:func:`league`), re-logged at every flush
``/excess``                     running average of the sum MSE minus the floor sum_n J_n(1):
                                K policies, then the lower bound (a constant)
``/slot_excess``                the slot's sum MSE minus the floor (K series)
``/avg_sum_mse``                running average of the covariance-trace sum MSE (K series)
``/avg_sum_sq_error``           running average of the actual sum squared error |x_hat - x|^2
``/outcome/p``                  state lanes, one per sensor: each packet decoded, lost, or lost
                                with p_fail >= ``DOOMED``, shaded by its power; gap: not sent
``/aoi/p``                      AoI tau_n of every sensor (N series)
``/mse/p``, ``/sq_error/p``     per sensor covariance-trace MSE and actual squared error
``/failure_probability/p``      points: exact failure probability of each scheduled packet
``/events/p``                   one text line per slot; ERROR when every scheduled packet is lost
``/state/s{n}/true``, ``/p``    true state (lines) vs remote estimate (points) of sensor n
``/csi/image``                  segmentation image (sensor x channel) of the gain level, in dB
``/allocation/p/image``         the same for transmit power, in ``POWER_STEP_DB`` steps of dBm
``.../rows``, ``.../cols``      the heatmaps' sensor and channel labels; ``/key``: sensor colours
==============================  ==================================================================

Sensor n has one colour in every view (:func:`sensor_colors`), policy k one colour
(:func:`policy_color`, named in the view titles, so no legend covers the data); series that are
NaN on most slots are points (a line needs two finite values in a row); lines draw the minimum
and the maximum of the slots that fall into one pixel, so a one-slot spike keeps its height
zoomed out.

Every row is stamped on the ``slot`` sequence timeline. Rows are buffered for ``flush_every``
slots and sent with ``send_columns`` (one call per entity per flush).
"""

from __future__ import annotations

import os
import re
import socket
import sys
from pathlib import Path
from urllib.parse import urlsplit

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from clients.api import EXIT_VIEWER, ClientError
from core.evaluate import CI_BATCHES, batch_means_half_width

DEFAULT_GRPC_URL = "rerun+http://127.0.0.1:9876/proxy"
APP_ID = "remote_estimation_allocator"
WINDOW = 200  # slots shown by the per-slot detail views, up to the time cursor
POWER_SPAN_DB = 30.0  # dBm colour range: p_max down to p_max / 1000 (below: the lowest step)
POWER_STEP_DB = 3.0  # power classes of the heatmaps and the outcome lanes
DOOMED = 0.99  # a packet sent with this failure probability or more was lost before it left
# Okabe-Ito (colour-blind safe) for policies, with the names the titles use; tab10 then
# golden-angle hues for sensors.
_POLICY_PALETTE = [(0, 114, 178), (230, 159, 0), (0, 158, 115), (204, 121, 167),
                   (86, 180, 233), (213, 94, 0), (240, 228, 66)]
_POLICY_COLOR_NAMES = ["blue", "orange", "green", "pink", "sky blue", "vermilion", "yellow"]
_BOUND_COLOR = (170, 170, 170)
# (state key, label, colour); the labels are short because the lanes print them in the cells.
_OUTCOMES = [("ok", "ok", (44, 190, 60)), ("lost", "lost", (255, 160, 0)),
             ("doomed", f"lost, p_fail ≥ {DOOMED:g},", (235, 30, 30))]
# Anchors of matplotlib's inferno, so the heatmaps read like the usual dark-to-bright scale.
_INFERNO = np.array([(0, 0, 4), (87, 16, 110), (188, 55, 84), (249, 142, 9), (252, 255, 164)],
                    dtype=np.float64)
_TAB10 = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
          (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]


def viewer_command() -> str:
    """How to start the rerun viewer from here: the one installed beside this Python (a venv's
    ``bin/rerun``, relative to the working directory where it is below it), else ``rerun``."""
    beside = Path(sys.executable).parent / "rerun"
    if not beside.is_file():
        return "rerun"
    try:
        return str(beside.relative_to(Path.cwd()))
    except ValueError:
        return str(beside)


def label(name: str) -> str:
    """An entity-path-safe label for a policy name."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", name).strip("_") or "policy"


def policy_color(k: int) -> tuple[int, int, int]:
    """The colour of the k-th policy of the run in every comparison view."""
    return _POLICY_PALETTE[k % len(_POLICY_PALETTE)]


def policy_key(labels: list[str], k: int) -> str:
    """``"actor (blue)"``: the k-th policy with its colour, as titles and the league name it."""
    return f"{labels[k]} ({_POLICY_COLOR_NAMES[k % len(_POLICY_COLOR_NAMES)]})"


def sensor_colors(n: int) -> np.ndarray:
    """(n, 3) uint8: one colour per sensor, used by every per-sensor view.

    tab10 for the first ten; beyond, hues a golden angle apart (no two neighbours alike), in
    HSV at fixed saturation and value.
    """
    hue = (np.arange(max(0, n - len(_TAB10))) * 0.618034 + 0.05) % 1.0
    k = (np.array([5.0, 3.0, 1.0]) + hue[:, None] * 6) % 6  # HSV -> RGB, per channel
    extra = 0.95 - 0.95 * 0.6 * np.clip(np.minimum(k, 4 - k), 0, 1)
    rgb = np.concatenate([np.asarray(_TAB10, dtype=np.float64) / 255, extra])[:n]
    return np.round(rgb * 255).astype(np.uint8)


def component_shades(color, dims: int) -> np.ndarray:
    """(dims, 3) uint8: the colour for x[0], mixed toward white for x[1], ..."""
    mix = np.linspace(0.0, 0.6, dims)[:, None]
    return np.round(np.asarray(color) * (1 - mix) + 255 * mix).astype(np.uint8)


def inferno(count: int, start: float = 0.0) -> np.ndarray:
    """(count, 3) uint8 colours from ``start`` (0: black) to the bright end of inferno."""
    at = np.linspace(start, 1.0, count) * (len(_INFERNO) - 1)
    return np.round(np.stack([np.interp(at, np.arange(len(_INFERNO)), _INFERNO[:, c])
                              for c in range(3)], -1)).astype(np.uint8)


def _dbm(watts) -> np.ndarray:
    """Watts to dBm (0 W gives -inf)."""
    with np.errstate(divide="ignore"):
        return 10 * np.log10(np.asarray(watts, dtype=np.float64) * 1e3)


def power_steps(p_max: float) -> np.ndarray:
    """The dBm of each power class, p_max first, ``POWER_STEP_DB`` apart over
    ``POWER_SPAN_DB``; the last class also holds everything below it."""
    return _dbm(p_max) - POWER_STEP_DB * np.arange(int(POWER_SPAN_DB // POWER_STEP_DB) + 1)


def power_class(watts, p_max: float) -> np.ndarray:
    """Index into :func:`power_steps` of each power (nearest step, clipped to the last)."""
    steps = power_steps(p_max)
    with np.errstate(invalid="ignore"):
        index = np.round((steps[0] - _dbm(watts)) / POWER_STEP_DB)
    return np.clip(np.nan_to_num(index, posinf=len(steps) - 1), 0, len(steps) - 1).astype(int)


def outcome_states(p_max: float) -> tuple[list[str], list[str], np.ndarray]:
    """The state values of the ``/outcome`` lanes, their labels and colours (RGBA uint32):
    one per outcome and power class, darker at lower power."""
    steps = power_steps(p_max)
    shade = 1.0 - 0.6 * np.arange(len(steps)) / max(1, len(steps) - 1)
    values, labels, colors = [], [], []
    for key, text, rgb in _OUTCOMES:
        for i, dbm in enumerate(steps):
            values.append(f"{key}{i}")
            labels.append(f"{text} {'≤ ' * (i == len(steps) - 1)}{dbm:.0f} dBm")
            r, g, b = np.round(np.asarray(rgb) * shade[i]).astype(np.uint32)
            colors.append((r << 24) | (g << 16) | (b << 8) | 0xFF)
    return values, labels, np.array(colors, dtype=np.uint32)


# ---------------------------------------------------------------------- scalar columns
class _ArrowBatch:
    """The smallest ComponentBatchLike: an arrow array and its descriptor."""

    def __init__(self, array: pa.Array, descriptor):
        self._array, self._descriptor = array, descriptor

    def as_arrow_array(self) -> pa.Array:
        return self._array

    def component_descriptor(self):
        return self._descriptor


def scalar_column(values: np.ndarray) -> rr.ComponentColumn:
    """A ``Scalars:scalars`` column: row i holds ``values[i]`` (float64, (B,) or (B, C)).

    What ``rr.Scalars.columns(scalars=values)`` builds, without its per-call Python overhead
    (about 0.2 ms, paid once per entity per flush).
    """
    values = np.array(values, dtype=np.float64)  # a copy: see Recorder.flush
    rows = values.shape[0]
    width = int(np.prod(values.shape[1:])) if values.ndim > 1 else 1
    descriptor = rr.Scalars.descriptor_scalars()
    return rr.ComponentColumn(descriptor, _ArrowBatch(pa.array(values.reshape(-1)), descriptor),
                              offsets=np.arange(rows + 1, dtype=np.int32) * width)


# ---------------------------------------------------------------------- the league table
def _pct(x: float) -> str:
    """A relative gap as a percentage with the digits that matter (25.5 %, 1266 %, 0.008 %)."""
    v = 100 * abs(x)
    if v < 1e-6:  # round-off of equal averages
        return "0 %"
    return f"{v:.0f} %" if v >= 100 else f"{v:.1f} %" if v >= 1 else f"{v:.2g} %"


def _half(x: np.ndarray) -> float | None:
    """95 % half width over ``CI_BATCHES`` batch means, None when too short or not finite."""
    if len(x) < 2 * CI_BATCHES:
        return None
    with np.errstate(invalid="ignore", over="ignore"):
        half = batch_means_half_width(x, CI_BATCHES)
    return half if np.isfinite(half) else None


def league(labels: list[str], sum_mse: np.ndarray, delivered: np.ndarray,
           scheduled: np.ndarray, bound: float, same: np.ndarray) -> str:
    """The standings after the T slots played, as markdown: the winner and the margins in
    words, then one row per policy, best first.

    Parameters
    ----------
    labels : K policy labels, in the run's order (colours follow it).
    sum_mse : (T, K) sum MSE of each slot.
    delivered, scheduled : (K,) packets decoded and sent so far.
    bound : the best known lower bound on the average sum MSE.
    same : (K, K) bool, policies j and k sent and delivered the same packets in every slot so
        far (on common random numbers they then have the same trace, whatever small
        differences of power their allocations had).

    Gaps to the best are paired over the same slots, so their interval is that of the mean of
    the per-slot differences, much narrower than the two separate intervals.
    """
    t, k = sum_mse.shape
    with np.errstate(invalid="ignore", over="ignore"):
        avg = sum_mse.mean(0)
    order = sorted(range(k), key=lambda i: (not np.isfinite(avg[i]), avg[i]))
    best = order[0]
    tied = [i for i in order if same[best, i]]
    first_same = {i: next(j for j in order if same[i, j]) for i in order}

    def value(i):
        return f"{avg[i]:.6g}" if np.isfinite(avg[i]) else "diverges"

    def gap(i):
        """(relative gap to the best, its 95 % half width or None)."""
        with np.errstate(invalid="ignore", over="ignore"):
            half = _half(sum_mse[:, i] - sum_mse[:, best])
            return (avg[i] - avg[best]) / avg[best], None if half is None else half / avg[best]

    names = [labels[i] for i in tied]
    if len(tied) > 1:
        head = f"## {' and '.join(names)} tie: {value(best)} each"
        words = [f"{' and '.join(names)} deliver the same packets in every slot"]
    else:
        half = _half(sum_mse[:, best])
        head = f"## {labels[best]} is best: {value(best)}" + (
            "" if half is None else f" ± {half:.2g}")
        words = []
    for i in order:
        if i in tied:
            continue
        if first_same[i] != i:
            words.append(f"{labels[i]} delivers the same packets as {labels[first_same[i]]} "
                         "in every slot")
        elif not np.isfinite(avg[i]):
            words.append(f"{labels[i]} diverges")
        else:
            rel, half = gap(i)
            noise = " (within noise)" if half is not None and half >= rel else ""
            words.append(f"{labels[i]} is {_pct(rel)} worse ({avg[i]:.4g} vs "
                         f"{avg[best]:.4g}){noise}")
    rows = ["| policy | avg sum MSE | ± 95 % | vs best | vs bound | delivered |",
            "|---|--:|--:|--:|--:|--:|"]
    for i in order:
        half = _half(sum_mse[:, i])
        if i in tied:
            versus = "best" if len(tied) == 1 else "tie"
        elif not np.isfinite(avg[i]):
            versus = "–"
        else:
            rel, rel_half = gap(i)
            versus = f"+{_pct(rel)}" + (f" ± {_pct(rel_half)}" if rel_half is not None else "")
        over = f"+{_pct(avg[i] / bound - 1)}" if np.isfinite(avg[i]) and bound > 0 else "–"
        rate = f"{100 * delivered[i] / scheduled[i]:.1f} %" if scheduled[i] else "–"
        rows.append(f"| {policy_key(labels, i)} | {value(i)} | "
                    f"{'–' if half is None else f'{half:.2g}'} | {versus} | {over} | {rate} |")
    notes = (f"After {t} slot{'s' * (t != 1)}. **avg sum MSE**: the slots' sum over sensors of "
             f"Tr f^τ(P̄), averaged; **± 95 %**: half width over {CI_BATCHES} batch means; "
             "**vs best**: on the same slots (common random numbers), ± its own interval; "
             f"**vs bound**: above {bound:.6g}, the best known lower bound on the average; "
             "**delivered**: decoded / sent packets.")
    return "\n".join([head, "", "; ".join(words) + "." if words else "", "", *rows, "", notes])


# ---------------------------------------------------------------------- blueprint
def blueprint(labels: list[str], n_sensors: int, floor: float,
              rival: int | None = None, identical: bool = False) -> rrb.Blueprint:
    """The default layout: who wins and by how much on the left, why on the right.

    ``labels[0]`` is the run's primary policy (the actor in ``make demo``) and ``rival`` the
    index of the best other policy (None: there is none); ``identical``: the two sent and
    delivered the same packets in every slot, which the titles say, since their lines then
    coincide.

    Left: the league table (:func:`league`); the running average sum MSE minus the floor
    sum_n J_n(1) of the two and the bound, linear; the same per slot. The other policies are
    in the league table (their series are logged, hidden here).

    Right: every packet of the two side by side, one lane per sensor, over the last ``WINDOW``
    slots (green decoded, orange lost, red lost with p_fail >= ``DOOMED``; darker: less
    power); then tabs: the two's AoI, MSE and failure probability per sensor beside a sensor
    colour key; channel gains and every policy's powers now; the two's state estimates; each
    policy's views and decoding log; the check of the covariance trace against the simulated
    squared error; About.
    The time panel is collapsed and follows the last slot, so a finished recording opens on its
    final state.
    """
    k = len(labels)
    pair = [0] if rival is None else [0, rival]
    shown = [i in pair for i in range(k)]
    who = " vs ".join(policy_key(labels, i) for i in pair)
    if identical:
        who = f"{policy_key(labels, 0)}, wide, = {policy_key(labels, rival)} in every slot"
    ts, hidden = rrb.TimeSeriesView, rrb.PlotLegend(visible=False)
    window = rrb.TimeAxis(view_range=rr.TimeRange(
        start=rrb.TimeRangeBoundary.cursor_relative(seq=-WINDOW),
        end=rrb.TimeRangeBoundary.cursor_relative()))

    def only(entity, visible):
        return {entity: rr.SeriesLines.from_fields(visible_series=visible)}

    left = rrb.Vertical(
        rrb.TextDocumentView(origin="/league", name="League table: who wins, by how much"),
        ts(origin="/excess", name=f"Running avg sum MSE − floor {floor:.4g}: {who}; bound "
                                  "grey; x: slot",
           overrides=only("/excess", shown + [True]), plot_legend=hidden),
        ts(origin="/slot_excess", name=f"Sum MSE − floor in each slot: {who}; x: slot",
           overrides=only("/slot_excess", shown), plot_legend=hidden),
        row_shares=[4, 3, 2],
    )
    # One view per policy, side by side: a view sorts its lanes by entity path, and two
    # stacked blocks of N lanes do not fit the height of a laptop screen.
    titles = [f"{labels[0]}: packets; green ok, orange lost, red lost at p_fail ≥ {DOOMED:g}"]
    if rival is not None:
        titles.append(f"{labels[rival]}: the same {WINDOW} slots" + (
            f", the same packets as {labels[0]}" if identical else
            f"; rows: sensors 0–{n_sensors - 1}; darker: less power; gap: not sent"))
    lanes = rrb.Horizontal(*[rrb.StateTimelineView(origin=f"/outcome/{labels[i]}", name=title,
                                                   time_view=window)
                             for i, title in zip(pair, titles)])

    def sensor_views(p):
        return [ts(origin=f"/aoi/{p}", name=f"{p}: AoI τ (slots) per sensor",
                   plot_legend=hidden, axis_x=window),
                ts(origin=f"/mse/{p}", name=f"{p}: MSE Tr f^τ(P̄) per sensor",
                   plot_legend=hidden, axis_x=window),
                ts(origin=f"/failure_probability/{p}", name=f"{p}: failure probability per "
                   "packet", plot_legend=hidden, axis_x=window)]

    def key():
        return rrb.Spatial2DView(origin="/key", name="Sensors", visual_bounds=rrb.VisualBounds2D(
            x_range=[-1.2, 1.2], y_range=[-0.7, n_sensors - 0.3]))

    per_sensor = rrb.Horizontal(
        rrb.Grid(*[v for i in pair for v in sensor_views(labels[i])], grid_columns=3),
        key(), column_shares=[9, 1], name="Per sensor")
    channels = rrb.Horizontal(
        rrb.Spatial2DView(origin="/csi", name="gain dB"),
        *[rrb.Spatial2DView(origin=f"/allocation/{p}", name=f"{p} dBm")
          for p in labels], name="Channels & power")
    markers = " ".join(f"{labels[i]} {'×○'[j]}" for j, i in enumerate(pair))
    states = rrb.Grid(
        *[ts(origin=f"/state/s{n}",
             contents=[f"+ /state/s{n}/true", *[f"+ /state/s{n}/{labels[i]}" for i in pair]],
             name=f"s{n}: x line, x̂ {markers}", plot_legend=hidden, axis_x=window)
          for n in range(n_sensors)], name="Estimates")
    log_columns = rrb.TextLogColumns(  # the body starts with the slot
        timeline_columns=[rrb.encodings.TimelineColumn("slot", visible=False)],
        text_log_columns=[rrb.encodings.TextLogColumn("EntityPath", visible=False),
                          rrb.encodings.TextLogColumn("LogLevel"),
                          rrb.encodings.TextLogColumn("Body")])
    each = rrb.Tabs(*[rrb.Vertical(
        rrb.Horizontal(*sensor_views(p), key(), column_shares=[3, 3, 3, 1]),
        rrb.TextLogView(origin=f"/events/{p}", columns=log_columns,
                        name=f"{p}: decoding log, a line per slot (WARN: a packet lost; "
                             "ERROR: every packet of the slot lost)"),
        name=p) for p in labels], name="Each policy")
    check = ts(origin="/", contents=["+ /avg_sum_mse", "+ /avg_sum_sq_error"],
               name="Check: trace vs actual",
               overrides={**only("/avg_sum_mse", shown), **only("/avg_sum_sq_error", shown)},
               plot_legend=hidden)
    detail = rrb.Tabs(per_sensor, channels, states, each, check,
                      rrb.TextDocumentView(origin="/about", name="About"))
    return rrb.Blueprint(
        rrb.Horizontal(left, rrb.Vertical(lanes, detail, row_shares=[4, 5]),
                       column_shares=[2, 3]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="slot", play_state="following"),
    )


# ---------------------------------------------------------------------- sinks
def _viewer_address(url: str) -> tuple[str, int]:
    parts = urlsplit(url)
    if parts.scheme not in ("rerun", "rerun+http", "rerun+https") or not parts.hostname:
        raise ClientError(f"--connect: expected rerun+http://HOST:PORT/proxy, got {url!r}",
                          EXIT_VIEWER)
    try:
        port = parts.port or 9876
    except ValueError:
        raise ClientError(f"--connect: bad port in {url!r}", EXIT_VIEWER) from None
    return parts.hostname, port


def check_viewer(url: str, timeout: float = 1.0) -> None:
    """Raise a one-line ClientError unless something listens at the viewer's gRPC address."""
    host, port = _viewer_address(url)
    try:
        socket.create_connection((host, port), timeout=timeout).close()
    except OSError as exc:
        raise ClientError(f"no rerun viewer at {url} ({exc.strerror or exc}); start one with "
                          "`rerun` or use --save FILE", EXIT_VIEWER) from None


def open_recording(sink: str, target: str | None,
                   recording_id: str | None = None) -> rr.RecordingStream:
    """A RecordingStream writing to ``sink``: "save" (target = path), "connect" (target = gRPC
    URL) or "spawn" (a native viewer on this machine). The :class:`Recorder` sends the
    blueprint once it has data to lay out."""
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    if sink == "save":
        path = Path(target)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "ab"):
                pass
        except OSError as exc:
            raise ClientError(f"--save: cannot write {path} ({exc.strerror or exc})") from None
        rec.save(path)
    elif sink == "connect":
        url = target or DEFAULT_GRPC_URL
        check_viewer(url)
        rec.connect_grpc(url)
    elif sink == "spawn":
        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                     or os.environ.get("WAYLAND_DISPLAY")):
            raise ClientError("--spawn: no display here (DISPLAY is not set); use --save FILE "
                              f"and open it with `{viewer_command()} FILE` where there is one",
                              EXIT_VIEWER)
        try:
            rec.spawn()
        except Exception as exc:  # the viewer binary missing, or failing to start
            raise ClientError(f"--spawn: could not start the rerun viewer ({exc})",
                              EXIT_VIEWER) from None
    else:
        raise ValueError(f"sink: {sink!r}")
    return rec


# ---------------------------------------------------------------------- the recorder
class Recorder:
    """Buffers slot records and sends them as columns every ``flush_every`` slots.

    Parameters
    ----------
    rec : the RecordingStream (from :func:`open_recording`).
    labels : policy labels, K of them (entity path components), the primary policy first.
    n_sensors, n_channels : N, M.
    state_dims : l_n of each plant (estimates are padded to max l_n in the records).
    gain_levels : (H,) power gains (the classes of ``/csi``).
    p_max : watts (the top power class).
    floor : sum_n J_n(1), the cost of delivering every packet (``/excess`` is measured from it).
    bound : the best known lower bound on the average sum MSE (>= floor).
    about : markdown shown in the About tab.
    flush_every : slots per batch; default: as many as there are entities (at least 64, at
        most 512), so that a flush costs about one ``send_columns`` call per slot.

    The league table is logged at every flush. The blueprint is sent at the first flush and
    again whenever the best policy other than the primary changes, or stops delivering the
    primary's packets, so the comparison follows the data (in a live viewer this resets the
    layout, rarely).
    """

    def __init__(self, rec: rr.RecordingStream, labels: list[str], n_sensors: int,
                 n_channels: int, state_dims: list[int], gain_levels, p_max: float,
                 floor: float, bound: float, about: str = "", flush_every: int | None = None):
        self.rec, self.labels = rec, [label(p) for p in labels]
        self.n, self.m, self.dims = n_sensors, n_channels, list(state_dims)
        self.floor, self.bound, self.p_max = float(floor), float(bound), float(p_max)
        self.gain_levels = np.asarray(gain_levels, dtype=np.float64)
        k, n = len(labels), n_sensors
        entities = 7 * k + 6 + n * (k + 1)
        auto = min(512, max(64, entities))
        self.flush_every = auto if flush_every is None else max(1, int(flush_every))
        b, m, l = self.flush_every, n_channels, max(state_dims)
        self._slot = np.zeros(b, dtype=np.int64)
        self._avg = np.zeros((b, k))
        self._avg_sq = np.zeros((b, k))
        self._sum = np.zeros((b, k))
        self._aoi = np.zeros((b, k, n))
        self._mse = np.zeros((b, k, n))
        self._sq = np.zeros((b, k, n))
        self._fail = np.zeros((b, k, n))
        self._outcome = np.zeros((b, k, n), dtype=np.int64)
        self._csi = np.zeros((b, n, m), dtype=np.uint8)
        self._power = np.zeros((b, k, n, m), dtype=np.uint8)
        self._state = np.zeros((b, n, l))
        self._est = np.zeros((b, k, n, l))
        self._text: list[list[str]] = [[] for _ in range(k)]
        self._level: list[list[str]] = [[] for _ in range(k)]
        self._rows = 0
        self.rows_sent = 0
        # The league's tallies over the whole run.
        self._history = np.zeros((b, k))  # every slot's sum MSE, grown by doubling
        self._delivered = np.zeros(k, dtype=np.int64)
        self._scheduled = np.zeros(k, dtype=np.int64)
        self._same = np.ones((k, k), dtype=bool)
        self.layout: tuple | None = None  # (rival, identical) of the blueprint sent last
        self._values = np.array(outcome_states(self.p_max)[0] + [""], dtype=object)
        self._static(about)

    def _static(self, about: str) -> None:
        log, n = self.rec.log, self.n
        sensors = [f"sensor {i}" for i in range(n)]
        colors = sensor_colors(n)
        values, texts, state_colors = outcome_states(self.p_max)
        for p in self.labels:
            for metric in ("aoi", "mse", "sq_error"):
                log(f"/{metric}/{p}", rr.SeriesLines(names=sensors, colors=colors,
                                                     aggregation_policy="minmax"), static=True)
            log(f"/failure_probability/{p}", rr.SeriesPoints(
                names=sensors, colors=colors, marker_sizes=[2.0] * n), static=True)
            log(f"/outcome/{p}", rr.StateConfiguration(values=values, labels=texts,
                                                       colors=state_colors), static=True)
        self._comparison_styles()
        for s, l in enumerate(self.dims):
            comps = [f"x[{j}]" for j in range(l)]
            log(f"/state/s{s}/true", rr.SeriesLines(
                names=[f"true {c}" for c in comps], colors=component_shades(colors[s], l),
                widths=[1.5] * l, aggregation_policy="minmax"), static=True)
            for k, p in enumerate(self.labels):
                log(f"/state/s{s}/{p}", rr.SeriesPoints(
                    names=[f"{p} {c}" for c in comps],
                    colors=component_shades(policy_color(k), l),
                    markers=["cross" if k == 0 else "circle"] * l, marker_sizes=[2.5] * l),
                    static=True)
        log("/key", rr.Points2D(np.c_[np.zeros(n), np.arange(n)], radii=0.0, colors=colors,
                                labels=sensors, show_labels=True), static=True)
        gain_db = 10 * np.log10(self.gain_levels)
        self._heatmap_frame("/csi", [(i, f"{db:.0f} dB", tuple(c)) for i, (db, c) in
                                     enumerate(zip(gain_db, inferno(len(gain_db))))])
        steps = power_steps(self.p_max)
        classes = [(0, "off", (0, 0, 0))] + [
            (i + 1, f"{'≤ ' * (i == len(steps) - 1)}{dbm:.0f} dBm", tuple(c))
            for i, (dbm, c) in enumerate(zip(steps, inferno(len(steps), 0.15)[::-1]))]
        for p in self.labels:
            self._heatmap_frame(f"/allocation/{p}", classes)
        if about:
            log("/about", rr.TextDocument(about, media_type="text/markdown"), static=True)

    def _heatmap_frame(self, origin: str, classes) -> None:
        """The classes (id, label, colour) of a sensor x channel heatmap at ``origin`` and its
        row and column labels, beside the image's cells (one unit each)."""
        log, n, m = self.rec.log, self.n, self.m
        log(origin, rr.AnnotationContext([rr.AnnotationInfo(id=i, label=text, color=c)
                                          for i, text, c in classes]), static=True)
        log(f"{origin}/image", rr.SegmentationImage.from_fields(
            format=rr.components.ImageFormat(width=m, height=n, channel_datatype="U8")),
            static=True)
        log(f"{origin}/rows", rr.Points2D(np.c_[np.full(n, -0.6), np.arange(n) + 0.5],
                                          radii=0.0, colors=sensor_colors(n),
                                          labels=[f"s{i}" for i in range(n)],
                                          show_labels=True), static=True)
        log(f"{origin}/cols", rr.Points2D(np.c_[np.arange(m) + 0.5, np.full(m, -0.4)],
                                          radii=0.0, colors=[(200, 200, 200)] * m,
                                          labels=[f"c{j}" for j in range(m)],
                                          show_labels=True), static=True)

    def _comparison_styles(self) -> None:
        """Series styles of the comparison entities, one colour per policy (run order)."""
        log, k = self.rec.log, len(self.labels)
        # The primary is drawn widest, first: a policy that plays exactly as it does is drawn
        # over it and leaves its colour visible at the edges.
        widths = [4.0] + [2.0] * (k - 1)
        colors = [policy_color(i) for i in range(k)]
        log("/excess", rr.SeriesLines(names=self.labels + ["bound"],
                                      colors=colors + [_BOUND_COLOR], widths=widths + [1.0],
                                      aggregation_policy="minmax"), static=True)
        log("/slot_excess", rr.SeriesLines(names=self.labels, colors=colors, widths=widths,
                                           aggregation_policy="minmax"), static=True)
        log("/avg_sum_mse", rr.SeriesLines(names=[f"{p} trace" for p in self.labels],
                                           colors=colors, widths=[2.5] * k), static=True)
        log("/avg_sum_sq_error", rr.SeriesLines(names=[f"{p} actual" for p in self.labels],
                                                colors=colors, widths=[1.0] * k), static=True)

    def add(self, record, avg_mse: np.ndarray, avg_sq_error: np.ndarray) -> None:
        """Buffer one :class:`clients.world.SlotRecord` and the running averages (K,)."""
        i = self._rows
        self._slot[i] = record.slot
        self._avg[i], self._avg_sq[i] = avg_mse, avg_sq_error
        self._sum[i] = record.mse.sum(-1)
        self._aoi[i], self._mse[i], self._sq[i] = record.aoi, record.mse, record.sq_error
        self._fail[i] = np.where(record.scheduled, record.failure, np.nan)
        kind = np.where(record.delivered, 0, np.where(record.failure >= DOOMED, 2, 1))
        steps = len(power_steps(self.p_max))
        self._outcome[i] = np.where(
            record.scheduled, kind * steps + power_class(record.power.sum(-1), self.p_max), -1)
        self._csi[i] = np.abs(np.log(record.csi)[..., None]
                              - np.log(self.gain_levels)).argmin(-1)
        self._power[i] = np.where(record.power > 0,
                                  power_class(record.power, self.p_max) + 1, 0)
        # The world re-anchors a far state to exactly 0: a gap there instead of a jump line.
        self._state[i] = np.where((record.state == 0).all(-1, keepdims=True), np.nan,
                                  record.state)
        self._est[i] = record.estimate
        self._delivered += record.delivered.sum(-1)
        self._scheduled += record.scheduled.sum(-1)
        packets = np.concatenate([record.scheduled, record.delivered], -1)
        self._same &= (packets[:, None] == packets[None]).all(-1)
        for k in range(len(self.labels)):
            text, level = _event_line(record, k)
            self._text[k].append(text)
            self._level[k].append(level)
        self._rows += 1
        if self._rows == self.flush_every:
            self.flush()

    def flush(self) -> None:
        """Send the buffered rows (one ``send_columns`` per entity), the league table and,
        when the comparison changed, the blueprint."""
        b = self._rows
        if b == 0:
            return
        send, n = self.rec.send_columns, self.n
        # send_columns wraps numpy buffers without copying and encodes them later, on
        # rerun's own thread: every array handed over is a copy, never a view of the
        # buffers that the next slots overwrite (which lost slots in recordings).
        index = [rr.TimeColumn("slot", sequence=self._slot[:b].copy())]

        def scalars(path, values):
            send(path, indexes=index, columns=[scalar_column(values)])

        def image(path, ids):
            send(path, indexes=index,
                 columns=rr.SegmentationImage.columns(buffer=ids.reshape(b, -1).copy()))

        scalars("/excess", np.column_stack([self._avg[:b], np.full(b, self.bound)]) - self.floor)
        scalars("/slot_excess", self._sum[:b] - self.floor)
        scalars("/avg_sum_mse", self._avg[:b])
        scalars("/avg_sum_sq_error", self._avg_sq[:b])
        image("/csi/image", self._csi[:b])
        for k, p in enumerate(self.labels):
            scalars(f"/aoi/{p}", self._aoi[:b, k])
            scalars(f"/mse/{p}", self._mse[:b, k])
            scalars(f"/sq_error/{p}", self._sq[:b, k])
            scalars(f"/failure_probability/{p}", self._fail[:b, k])
            send(f"/outcome/{p}", indexes=index, columns=rr.StateChange.columns(
                state=self._values[self._outcome[:b, k].reshape(-1)].tolist()).partition(
                np.full(b, n)))
            send(f"/events/{p}", indexes=index,
                 columns=rr.TextLog.columns(text=self._text[k], level=self._level[k]))
            image(f"/allocation/{p}/image", self._power[:b, k])
            self._text[k], self._level[k] = [], []
        for s, l in enumerate(self.dims):
            scalars(f"/state/s{s}/true", self._state[:b, s, :l])
            for k, p in enumerate(self.labels):
                scalars(f"/state/s{s}/{p}", self._est[:b, k, s, :l])
        t = self.rows_sent + b
        if t > len(self._history):
            self._history = np.concatenate([self._history[:self.rows_sent],
                                            np.zeros((t, len(self.labels)))])
        self._history[self.rows_sent:t] = self._sum[:b]
        sums = self._history[:t]
        send("/league", indexes=[rr.TimeColumn("slot", sequence=self._slot[b - 1:b].copy())],
             columns=rr.TextDocument.columns(
                 text=[league(self.labels, sums, self._delivered, self._scheduled, self.bound,
                              self._same)], media_type=["text/markdown"]))
        layout = self._layout(sums)
        if layout != self.layout:
            self.rec.send_blueprint(blueprint(self.labels, n, self.floor, *layout))
            self.layout = layout
        self.rows_sent += b
        self._rows = 0

    def _layout(self, sums: np.ndarray) -> tuple[int | None, bool]:
        """(the best policy other than the primary, whether it delivered the primary's packets
        in every slot)."""
        if len(self.labels) == 1:
            return None, False
        with np.errstate(invalid="ignore", over="ignore"):
            avg = sums.mean(0)[1:]
        rival = 1 + int(np.argmin(np.where(np.isnan(avg), np.inf, avg)))
        return rival, bool(self._same[0, rival])

    def close(self) -> None:
        """Flush, then close the sink (writes the .rrd footer)."""
        self.flush()
        self.rec.flush()
        self.rec.disconnect()


def _event_line(record, k: int) -> tuple[str, str]:
    """One slot's decoding outcome for policy k: (text, level); ERROR when every scheduled
    packet (two or more) is lost in the same slot."""
    sched = np.flatnonzero(record.scheduled[k])
    head = f"slot {record.slot}: "
    if sched.size == 0:
        return head + "nothing scheduled", "DEBUG"
    ok = [int(n) for n in sched if record.delivered[k, n]]
    bad = [int(n) for n in sched if not record.delivered[k, n]]
    decoded = "decoded " + (", ".join(f"s{n}" for n in ok) or "none")
    if not bad:
        return head + decoded, "INFO"
    lost = "lost " + ", ".join(f"s{n} (p_fail {record.failure[k, n]:.2g})" for n in bad)
    if ok or len(bad) < 2:
        return f"{head}{decoded}; {lost}", "WARN"
    return f"{head}ALL {len(bad)} scheduled packets {lost}", "ERROR"

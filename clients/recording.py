"""rerun side of the client: what is logged, how it is batched, and the default blueprint.

Entities are named metric first (rerun 0.41 blueprint filters like ``$origin/*/aoi`` match
nothing; ``/**`` suffixes work). ``p`` is a policy label (the actor's, e.g. ``ppo``, then the
baselines), ``n`` a sensor index. The comparison entities hold one series per policy, in the
order of the run with the actor first, because the viewer lists the series of one entity in
that order but sorts separate entities by path (alphabetically):

==============================  ==================================================================
``/excess``                     running average of the sum MSE minus the floor sum_n J_n(1):
                                K policies, then the lower bound (a constant)
``/excess_log10``               log10 of ``/excess`` (NaN where it is 0, e.g. a bound = floor)
``/slot_excess``                the slot's sum MSE minus the floor (K series)
``/avg_sum_mse``                running average of the covariance-trace sum MSE (K series)
``/avg_sum_sq_error``           running average of the actual sum squared error |x_hat - x|^2
``/aoi/p``                      AoI tau_n of every sensor (N series)
``/mse/p``, ``/sq_error/p``     per sensor covariance-trace MSE and actual squared error
``/failure_probability/p``      points: exact failure probability of each scheduled packet
``/delivered/p``, ``/lost/p``   points at height n for each sensor n decoded / lost in the slot
``/events/p``                   one text line per slot; ERROR when every scheduled packet is lost
``/state/s{n}/true``, ``/p``    true state (lines) vs remote estimate (points) of sensor n
``/csi``                        tensor (sensor x channel) of channel power gains, dB
``/allocation/p``               tensor (sensor x channel) of transmit power, dBm
``/legend/csi``, ``/legend/allocation``  the colour scales of the two heatmaps (1 x 64 ramps)
==============================  ==================================================================

Sensor n has one colour in every view (:func:`sensor_colors`); series that are NaN on most
slots are points (a line needs two finite values in a row); lines draw the minimum and the
maximum of the slots that fall into one pixel, so a one-slot spike keeps its height zoomed out.

Every row is stamped on the ``slot`` sequence timeline. Rows are buffered for ``flush_every``
slots and sent with ``send_columns`` (one call per entity per flush), tensors included: rerun's
``Tensor.columns`` refuses batches, so :func:`tensor_column` builds the arrow column itself.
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

DEFAULT_GRPC_URL = "rerun+http://127.0.0.1:9876/proxy"
APP_ID = "remote_estimation_allocator"
NEAR = 0.10  # a policy within 10 % of the best running average is compared on a linear scale
STATE_WINDOW = 100  # slots shown in the state views, up to the time cursor
POWER_SPAN_DB = 30.0  # dBm colour range: p_max down to p_max / 1000 (below: as good as off)
RAMP = 64  # cells of a heatmap's colour-scale legend
# Relative size of the round-off in a running mean of costs that all equal the floor: an
# excess below it is 0, not a value to take the log10 of.
_ROUNDOFF = 1e-9
# Okabe-Ito (colour-blind safe) for policies; tab10 then golden-angle hues for sensors.
_POLICY_PALETTE = [(0, 114, 178), (230, 159, 0), (0, 158, 115), (204, 121, 167),
                   (86, 180, 233), (213, 94, 0), (240, 228, 66)]
_BOUND_COLOR = (235, 235, 235)
_LOST_COLOR = (255, 40, 40)
_TAB10 = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
          (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]


def label(name: str) -> str:
    """An entity-path-safe label for a policy name."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", name).strip("_") or "policy"


def policy_color(k: int) -> tuple[int, int, int]:
    """The colour of the k-th policy of the run in every comparison view."""
    return _POLICY_PALETTE[k % len(_POLICY_PALETTE)]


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
    """(dims, 3) uint8: the sensor's colour for x[0], mixed toward white for x[1], ..."""
    mix = np.linspace(0.0, 0.6, dims)[:, None]
    return np.round(np.asarray(color) * (1 - mix) + 255 * mix).astype(np.uint8)


def near_policies(avg: np.ndarray) -> list[bool]:
    """Which policies are within ``NEAR`` of the best running average sum MSE (K,)."""
    avg = np.asarray(avg, dtype=np.float64)
    return (avg <= (1 + NEAR) * np.min(avg)).tolist()


def _dbm(watts, lo: float = -np.inf) -> np.ndarray:
    """Watts to dBm, clipped below at ``lo`` (0 W gives ``lo``)."""
    with np.errstate(divide="ignore"):
        return np.maximum(10 * np.log10(watts * 1e3), lo)


# ---------------------------------------------------------------------- tensor columns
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
    values = np.ascontiguousarray(values, dtype=np.float64)
    rows = values.shape[0]
    width = int(np.prod(values.shape[1:])) if values.ndim > 1 else 1
    descriptor = rr.Scalars.descriptor_scalars()
    return rr.ComponentColumn(descriptor, _ArrowBatch(pa.array(values.reshape(-1)), descriptor),
                              offsets=np.arange(rows + 1, dtype=np.int32) * width)


_TENSOR_TYPE = None


def _tensor_type() -> pa.DataType:
    """The arrow type rerun gives ``Tensor:data`` (read off a one-tensor batch)."""
    global _TENSOR_TYPE
    if _TENSOR_TYPE is None:
        probe = rr.Tensor(np.zeros((1, 1), np.float32), dim_names=["a", "b"])
        _TENSOR_TYPE = next(b for b in probe.as_component_batches()
                            if b.component_descriptor().component == "Tensor:data"
                            ).as_arrow_array().type
    return _TENSOR_TYPE


def tensor_column(stack: np.ndarray, dim_names) -> rr.ComponentColumn:
    """A ``Tensor:data`` column of ``len(stack)`` float32 tensors of shape ``stack.shape[1:]``.

    Built directly in arrow (struct of shape, names and a dense-union buffer with only the F32
    arm used), so a batch of slots costs one ``send_columns`` call.
    """
    stack = np.ascontiguousarray(stack, dtype=np.float32)
    rows, shape = stack.shape[0], stack.shape[1:]
    size, dims = int(np.prod(shape)), len(shape)
    st = _tensor_type()
    buf_type = st.field("buffer").type
    offsets = np.arange(rows + 1, dtype=np.int32)
    shape_arr = pa.ListArray.from_arrays(
        offsets * dims, pa.array(np.tile(np.asarray(shape, np.uint64), rows)),
        type=st.field("shape").type)
    names_arr = pa.ListArray.from_arrays(
        offsets * dims, pa.array(list(dim_names) * rows, type=pa.string()),
        type=st.field("names").type)
    children, code = [], None
    for i in range(buf_type.num_fields):
        f = buf_type.field(i)
        if f.name == "F32":
            code = buf_type.type_codes[i]
            children.append(pa.ListArray.from_arrays(offsets * size, pa.array(stack.reshape(-1)),
                                                     type=f.type))
        elif f.type == pa.null():
            children.append(pa.nulls(0))
        else:
            children.append(pa.array([], type=f.type))
    union = pa.UnionArray.from_buffers(
        buf_type, rows,
        [None, pa.py_buffer(np.full(rows, code, np.int8)), pa.py_buffer(offsets[:-1].copy())],
        children=children)
    data = pa.StructArray.from_arrays([shape_arr, names_arr, union], fields=list(st))
    descriptor = rr.Tensor.descriptor_data()
    return rr.ComponentColumn(descriptor, _ArrowBatch(data, descriptor))


# ---------------------------------------------------------------------- blueprint
def blueprint(labels: list[str], n_sensors: int, floor: float, bound: float,
              scales: dict[str, tuple[float, float]], near: list[bool] | None = None
              ) -> rrb.Blueprint:
    """The default layout; each view answers one question.

    Left, the comparison (x: slot; ``near``: the policies within ``NEAR`` of the best, default
    all; the others stay listed, greyed, in the first view's legend):

    - *Which leader wins, and how far from the bound?* ``/excess`` of the near policies and the
      bound, linear: running average sum MSE minus the floor sum_n J_n(1).
    - *By how many decades do the others lose?* ``/excess_log10`` of every policy (rerun has
      no log axis, so the values are log10 and the title says so).
    - *When do the leaders pay?* ``/slot_excess`` of the near policies, per slot.

    Right, why: the channel gains (dB) and each policy's transmit powers (dBm) now, each
    heatmap above its colour scale (``scales``: the (low, high) of ``csi`` and
    ``allocation``); then one tab per policy holding its AoI, MSE and failure probability
    per sensor, decoded and lost packets (a column of crosses: every packet lost together)
    and its decoding log; a tab of every sensor's true state vs estimate over the
    last ``STATE_WINDOW`` slots; a check that the covariance trace matches the simulated
    squared error; and About. The time panel is collapsed and follows the last slot, so a
    finished recording opens on its final state.
    """
    k = len(labels)
    near = [True] * k if near is None else list(near)
    ts, hidden = rrb.TimeSeriesView, rrb.PlotLegend(visible=False)
    # Running averages settle, so the first slots matter least: the legends sit over them.
    corner = rrb.PlotLegend("LeftTop")
    column = rrb.encodings.TextLogColumn
    log_columns = rrb.TextLogColumns(  # the body starts with the slot
        timeline_columns=[rrb.encodings.TimelineColumn("slot", visible=False)],
        text_log_columns=[column("EntityPath", visible=False), column("LogLevel"),
                          column("Body")])

    def only(entity, visible):
        return {entity: rr.SeriesLines.from_fields(visible_series=visible)}

    left = rrb.Vertical(
        ts(origin="/excess", name=f"Leaders vs bound: avg sum MSE − floor {floor:.4g} "
                                  "(linear); x: slot",
           overrides=only("/excess", near + [True]), plot_legend=corner),
        ts(origin="/excess_log10", name="log10(avg sum MSE − floor), every policy; x: slot",
           overrides=only("/excess_log10", [True] * k + [bound > floor]), plot_legend=corner),
        ts(origin="/slot_excess",
           name="Sum MSE − floor in each slot, leaders (colours as above); x: slot",
           overrides=only("/slot_excess", near), plot_legend=hidden),
        row_shares=[3, 3, 2],
    )

    def heatmap(origin, name):
        return rrb.TensorView(origin=origin, name=name, view_fit="fill",
                              scalar_mapping=rrb.TensorScalarMapping(colormap="inferno"))

    def with_scale(view, entity, what, unit, low):
        lo, hi = scales[entity]
        return rrb.Vertical(view, heatmap(f"/legend/{entity}", f"↑ {what} {unit}: {low} "
                                          f"{lo:.0f} … yellow {hi:.0f}"), row_shares=[4, 1])

    def policy_tab(p):
        return rrb.Vertical(rrb.Horizontal(
            ts(origin=f"/aoi/{p}", name="AoI τ (slots) per sensor", plot_legend=hidden),
            ts(origin=f"/mse/{p}", name="MSE Tr f^τ(P̄) per sensor", plot_legend=hidden),
            ts(origin=f"/failure_probability/{p}", name="Failure probability per packet",
               plot_legend=hidden)), rrb.Horizontal(
            ts(origin="/", contents=[f"+ /delivered/{p}", f"+ /lost/{p}"],
               name="Decoded • / lost × at row n = sensor n", plot_legend=hidden),
            rrb.TextLogView(origin=f"/events/{p}", name="Decoding log (ERROR: all lost)",
                            columns=log_columns), column_shares=[2, 3]), name=p)

    window = rrb.TimeAxis(view_range=rr.TimeRange(
        start=rrb.TimeRangeBoundary.cursor_relative(seq=-STATE_WINDOW),
        end=rrb.TimeRangeBoundary.cursor_relative()))
    states = rrb.Grid(
        *[ts(origin=f"/state/s{n}", contents=[f"+ /state/s{n}/true", f"+ /state/s{n}/{labels[0]}"],
             name=f"s{n}: x line, x̂ {labels[0]} ×", plot_legend=hidden, axis_x=window)
          for n in range(n_sensors)], name=f"States (last {STATE_WINDOW} slots)")
    matrices = rrb.Horizontal(
        with_scale(heatmap("/csi", "Channel power gain (rows: sensors, cols: channels)"),
                   "csi", "gain", "dB", "black"),
        with_scale(rrb.Tabs(*[heatmap(f"/allocation/{p}", p) for p in labels]),
                   "allocation", "power", "dBm", "black off or ≤"),
    )
    check = ts(origin="/", contents=["+ /avg_sum_mse", "+ /avg_sum_sq_error"],
               name="Check: running avg of trace (thick) vs actual |x̂−x|² (thin)",
               overrides={**only("/avg_sum_mse", near), **only("/avg_sum_sq_error", near)})
    detail = rrb.Tabs(*[policy_tab(p) for p in labels], states, check,
                      rrb.TextDocumentView(origin="/about", name="About"))
    return rrb.Blueprint(
        rrb.Horizontal(left, rrb.Vertical(matrices, detail, row_shares=[2, 4]),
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
                              "and open it with `rerun FILE` where there is one", EXIT_VIEWER)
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
    labels : policy labels, K of them (entity path components).
    n_sensors, n_channels : N, M.
    state_dims : l_n of each plant (estimates are padded to max l_n in the records).
    gain_levels : (H,) power gains (sets the colour range of ``/csi``).
    p_max : watts (colour range of ``/allocation``).
    floor : sum_n J_n(1), the cost of delivering every packet (``/excess`` is measured from it).
    bound : the best known lower bound on the average sum MSE (>= floor).
    about : markdown shown in the About tab.
    flush_every : slots per batch; default: as many as there are entities (at least 64, at
        most 512), so that a flush costs about one ``send_columns`` call per slot.

    The blueprint is sent at the first flush and again whenever the set of policies within
    ``NEAR`` of the best changes, so the comparison views follow the data (in a live viewer
    this resets the layout, rarely: only when a policy crosses that line).
    """

    def __init__(self, rec: rr.RecordingStream, labels: list[str], n_sensors: int,
                 n_channels: int, state_dims: list[int], gain_levels, p_max: float,
                 floor: float, bound: float, about: str = "", flush_every: int | None = None):
        self.rec, self.labels = rec, [label(p) for p in labels]
        self.n, self.m, self.dims = n_sensors, n_channels, list(state_dims)
        self.floor, self.bound = float(floor), float(bound)
        k, n = len(labels), n_sensors
        entities = 8 * k + 6 + n * (k + 1)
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
        self._deliv = np.zeros((b, k, n))
        self._lost = np.zeros((b, k, n))
        self._csi = np.zeros((b, n, m), dtype=np.float32)
        self._power = np.zeros((b, k, n, m), dtype=np.float32)
        self._state = np.zeros((b, n, l))
        self._est = np.zeros((b, k, n, l))
        self._text: list[list[str]] = [[] for _ in range(k)]
        self._level: list[list[str]] = [[] for _ in range(k)]
        self._rows = 0
        self.rows_sent = 0
        self.near: list[bool] | None = None  # the split of the blueprint sent last
        self._static(gain_levels, p_max, about)

    def _static(self, gain_levels, p_max: float, about: str) -> None:
        log, n = self.rec.log, self.n
        sensors = [f"sensor {i}" for i in range(n)]
        colors = sensor_colors(n)
        for p in self.labels:
            for metric in ("aoi", "mse", "sq_error"):
                log(f"/{metric}/{p}", rr.SeriesLines(names=sensors, colors=colors,
                                                     aggregation_policy="minmax"), static=True)
            log(f"/failure_probability/{p}", rr.SeriesPoints(
                names=sensors, colors=colors, marker_sizes=[2.0] * n), static=True)
            log(f"/delivered/{p}", rr.SeriesPoints(names=sensors, colors=colors,
                                                   marker_sizes=[2.0] * n), static=True)
            log(f"/lost/{p}", rr.SeriesPoints(
                names=[f"lost {s}" for s in sensors], colors=[_LOST_COLOR] * n,
                markers=["cross"] * n, marker_sizes=[5.0] * n), static=True)
        self._comparison_styles(np.full(len(self.labels), np.nan))
        for s, l in enumerate(self.dims):
            shades = component_shades(colors[s], l)
            comps = [f"x[{j}]" for j in range(l)]
            log(f"/state/s{s}/true", rr.SeriesLines(names=[f"true {c}" for c in comps],
                                                   colors=shades, widths=[1.5] * l,
                                                   aggregation_policy="minmax"), static=True)
            for p in self.labels:
                log(f"/state/s{s}/{p}", rr.SeriesPoints(
                    names=[f"{p} {c}" for c in comps], colors=shades, markers=["cross"] * l,
                    marker_sizes=[2.5] * l), static=True)
        gain_db = 10 * np.log10(np.asarray(gain_levels, dtype=np.float64))
        hi = float(_dbm(np.float64(p_max)))
        self._ranges = {"csi": (float(gain_db.min()), float(gain_db.max())),
                        "allocation": (hi - POWER_SPAN_DB, hi)}
        for entity, (lo, top) in self._ranges.items():
            log(f"/legend/{entity}", rr.Tensor(
                np.linspace(lo, top, RAMP, dtype=np.float32)[None],
                dim_names=["", f"{lo:.0f} … {top:.0f}"], value_range=[lo, top]), static=True)
        log("/csi", rr.Tensor.from_fields(value_range=self._ranges["csi"]), static=True)
        for p in self.labels:
            log(f"/allocation/{p}", rr.Tensor.from_fields(value_range=self._ranges["allocation"]),
                static=True)
        if about:
            log("/about", rr.TextDocument(about, media_type="text/markdown"), static=True)

    def _comparison_styles(self, avg: np.ndarray) -> None:
        """Series styles of the comparison entities; the legend names carry the running
        averages ``avg`` (K,), so the legend reads as a league table."""
        log, k = self.rec.log, len(self.labels)
        # The actor is drawn widest, first: a baseline that plays exactly as it does is drawn
        # over it and leaves its colour visible at the edges.
        widths = [4.0] + [2.0] * (k - 1)
        named = [p if not np.isfinite(a) else f"{p} {a:.6g}" for p, a in zip(self.labels, avg)]
        colors = [policy_color(i) for i in range(k)]
        bound = [f"bound {self.bound:.6g}"]
        for entity in ("/excess", "/excess_log10"):
            log(entity, rr.SeriesLines(names=named + bound, colors=colors + [_BOUND_COLOR],
                                       widths=widths + [1.5], aggregation_policy="minmax"),
                static=True)
        log("/slot_excess", rr.SeriesLines(names=named, colors=colors, widths=widths,
                                           aggregation_policy="minmax"), static=True)
        log("/avg_sum_mse", rr.SeriesLines(names=[f"{p} trace" for p in self.labels],
                                           colors=colors, widths=[2.5] * k), static=True)
        log("/avg_sum_sq_error", rr.SeriesLines(names=[f"{p} actual" for p in self.labels],
                                                colors=colors, widths=[1.0] * k), static=True)

    def add(self, record, avg_mse: np.ndarray, avg_sq_error: np.ndarray) -> None:
        """Buffer one :class:`clients.world.SlotRecord` and the running averages (K,)."""
        i = self._rows
        sensor = np.arange(self.n)
        self._slot[i] = record.slot
        self._avg[i], self._avg_sq[i] = avg_mse, avg_sq_error
        self._sum[i] = record.mse.sum(-1)
        self._aoi[i], self._mse[i], self._sq[i] = record.aoi, record.mse, record.sq_error
        self._fail[i] = np.where(record.scheduled, record.failure, np.nan)
        self._deliv[i] = np.where(record.delivered, sensor, np.nan)
        self._lost[i] = np.where(record.scheduled & ~record.delivered, sensor, np.nan)
        self._csi[i] = record.csi
        self._power[i] = record.power
        self._state[i], self._est[i] = record.state, record.estimate
        for k in range(len(self.labels)):
            text, level = _event_line(record, k)
            self._text[k].append(text)
            self._level[k].append(level)
        self._rows += 1
        if self._rows == self.flush_every:
            self.flush()

    def flush(self) -> None:
        """Send the buffered rows (one ``send_columns`` per entity), then the legend names
        and, when the near set changed, the blueprint."""
        b = self._rows
        if b == 0:
            return
        send = self.rec.send_columns
        index = [rr.TimeColumn("slot", sequence=self._slot[:b])]

        def scalars(path, values):
            send(path, indexes=index, columns=[scalar_column(values)])

        def tensors(path, values):
            send(path, indexes=index, columns=[tensor_column(values, ["sensor", "channel"])])

        excess = np.column_stack([self._avg[:b], np.full(b, self.bound)]) - self.floor
        with np.errstate(divide="ignore", invalid="ignore"):
            scalars("/excess", excess)
            scalars("/excess_log10", np.where(excess > _ROUNDOFF * self.floor, np.log10(excess),
                                              np.nan))
            tensors("/csi", 10 * np.log10(self._csi[:b]))
        scalars("/slot_excess", self._sum[:b] - self.floor)
        scalars("/avg_sum_mse", self._avg[:b])
        scalars("/avg_sum_sq_error", self._avg_sq[:b])
        power = _dbm(self._power[:b], self._ranges["allocation"][0])
        for k, p in enumerate(self.labels):
            scalars(f"/aoi/{p}", self._aoi[:b, k])
            scalars(f"/mse/{p}", self._mse[:b, k])
            scalars(f"/sq_error/{p}", self._sq[:b, k])
            scalars(f"/failure_probability/{p}", self._fail[:b, k])
            scalars(f"/delivered/{p}", self._deliv[:b, k])
            scalars(f"/lost/{p}", self._lost[:b, k])
            send(f"/events/{p}", indexes=index,
                 columns=rr.TextLog.columns(text=self._text[k], level=self._level[k]))
            tensors(f"/allocation/{p}", power[:, k])
            self._text[k], self._level[k] = [], []
        for s, l in enumerate(self.dims):
            scalars(f"/state/s{s}/true", self._state[:b, s, :l])
            for k, p in enumerate(self.labels):
                scalars(f"/state/s{s}/{p}", self._est[:b, k, s, :l])
        self._comparison_styles(self._avg[b - 1])
        near = near_policies(self._avg[b - 1])
        if near != self.near:
            self.rec.send_blueprint(blueprint(self.labels, self.n, self.floor, self.bound,
                                              self._ranges, near))
            self.near = near
        self.rows_sent += b
        self._rows = 0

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

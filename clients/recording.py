"""rerun side of the client: what is logged, how it is batched, and the default blueprint.

Entities are named metric first (rerun 0.41 blueprint filters like ``$origin/*/aoi`` match
nothing; ``/**`` suffixes work), one entity per metric holding every sensor, with ``p`` the
policy label (``ppo``, ``greedy``, ...) and ``n`` the sensor index:

==============================  ==================================================================
``/avg_sum_mse/p``              running average of the sum MSE (covariance traces), all policies
``/avg_sum_sq_error/p``         running average of the actual sum squared error |x_hat - x|^2
``/sum_mse/p``                  sum MSE of the slot, sum_n Tr(f^tau_n(P_bar_n))
``/aoi/p``                      AoI tau_n of every sensor (N series)
``/mse/p``, ``/sq_error/p``     per sensor covariance-trace MSE and actual squared error
``/failure_probability/p``      exact failure probability of each scheduled packet (NaN: idle)
``/delivered/p``                points at height n for each sensor n decoded in the slot
``/events/p``                   one text line per slot: delivered, failed (with probability)
``/state/s{n}/true``, ``/p``    true state vs remote estimate of sensor n (re-anchored frame)
``/csi``                        tensor (sensor x channel) of log10 power gains
``/allocation/p``               tensor (sensor x channel) of transmit power, watts
==============================  ==================================================================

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
MAX_STATE_VIEWS = 9  # sensors whose true-vs-estimate plot is in the default layout
_PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
            (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
_TRUE_COLOR = (235, 235, 235)


def label(name: str) -> str:
    """An entity-path-safe label for a policy name."""
    return re.sub(r"[^A-Za-z0-9_-]+", "_", name).strip("_") or "policy"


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
def blueprint(labels: list[str], n_sensors: int) -> rrb.Blueprint:
    """Default layout: policy comparison left, channels / allocation / states / events right."""
    def per_policy(make):
        return [make(p) for p in labels]

    ts = rrb.TimeSeriesView
    left = rrb.Vertical(
        ts(origin="/avg_sum_mse", name="Average sum MSE (covariance trace), all policies"),
        ts(origin="/sum_mse", name="Sum MSE per slot, all policies"),
        rrb.Tabs(*per_policy(lambda p: ts(origin=f"/aoi/{p}", name=f"AoI per sensor: {p}"))),
    )
    matrices = rrb.Horizontal(
        rrb.TensorView(origin="/csi", name="Channel gain log10 (sensor x channel)",
                       scalar_mapping=rrb.TensorScalarMapping(colormap="viridis"),
                       view_fit="fill"),
        rrb.Tabs(*per_policy(lambda p: rrb.TensorView(
            origin=f"/allocation/{p}", name=f"Transmit power W: {p}",
            scalar_mapping=rrb.TensorScalarMapping(colormap="inferno"), view_fit="fill"))),
    )
    # True state and the first policy's estimate (the other policies' are one click away).
    states = rrb.Grid(
        *[ts(origin=f"/state/s{n}", contents=[f"+ /state/s{n}/true", f"+ /state/s{n}/{labels[0]}"],
             name=f"s{n}: x vs x̂ {labels[0]}",
             plot_legend=rrb.PlotLegend(visible=False))
          for n in range(min(n_sensors, MAX_STATE_VIEWS))], name="States")
    detail = rrb.Tabs(
        states,
        ts(origin="/", contents=["+ /avg_sum_mse/**", "+ /avg_sum_sq_error/**"],
           name="Trace vs actual squared error (running averages)"),
        *per_policy(lambda p: ts(origin=f"/mse/{p}", name=f"MSE per sensor: {p}")),
        *per_policy(lambda p: ts(origin=f"/failure_probability/{p}",
                                 name=f"Failure probability: {p}")),
        rrb.TextDocumentView(origin="/about", name="About"),
    )
    events = rrb.Tabs(
        *per_policy(lambda p: ts(origin=f"/delivered/{p}", name=f"Decoded sensors: {p}")),
        *per_policy(lambda p: rrb.TextLogView(origin=f"/events/{p}", name=f"Decoding: {p}")),
    )
    return rrb.Blueprint(
        rrb.Horizontal(left, rrb.Vertical(matrices, detail, events, row_shares=[2, 3, 2]),
                       column_shares=[2, 3]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        # Not the collapsed time panel: its density graph panics in the 0.41 viewer
        # ("slice index starts at .. but ends at .." in re_time_panel) at some window widths.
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


def open_recording(sink: str, target: str | None, bp: rrb.Blueprint,
                   recording_id: str | None = None) -> rr.RecordingStream:
    """A RecordingStream writing to ``sink``: "save" (target = path), "connect" (target = gRPC
    URL) or "spawn" (a native viewer on this machine)."""
    rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
    if sink == "save":
        path = Path(target)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "ab"):
                pass
        except OSError as exc:
            raise ClientError(f"--save: cannot write {path} ({exc.strerror or exc})") from None
        rec.save(path, default_blueprint=bp)
    elif sink == "connect":
        url = target or DEFAULT_GRPC_URL
        check_viewer(url)
        rec.connect_grpc(url, default_blueprint=bp)
    elif sink == "spawn":
        if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                     or os.environ.get("WAYLAND_DISPLAY")):
            raise ClientError("--spawn: no display here (DISPLAY is not set); use --save FILE "
                              "and open it with `rerun FILE` where there is one", EXIT_VIEWER)
        try:
            rec.spawn(default_blueprint=bp)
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
    about : markdown shown in the About tab.
    flush_every : slots per batch; default: as many as there are entities (at least 64, at
        most 512), so that a flush costs about one ``send_columns`` call per slot.
    """

    def __init__(self, rec: rr.RecordingStream, labels: list[str], n_sensors: int,
                 n_channels: int, state_dims: list[int], gain_levels, p_max: float,
                 about: str = "", flush_every: int | None = None):
        self.rec, self.labels = rec, [label(p) for p in labels]
        self.n, self.m, self.dims = n_sensors, n_channels, list(state_dims)
        entities = len(labels) * 10 + 1 + n_sensors * (len(labels) + 1)
        auto = min(512, max(64, entities))
        self.flush_every = auto if flush_every is None else max(1, int(flush_every))
        k, n, m, b, l = len(labels), n_sensors, n_channels, self.flush_every, max(state_dims)
        self._slot = np.zeros(b, dtype=np.int64)
        self._avg = np.zeros((b, k))
        self._avg_sq = np.zeros((b, k))
        self._sum = np.zeros((b, k))
        self._aoi = np.zeros((b, k, n))
        self._mse = np.zeros((b, k, n))
        self._sq = np.zeros((b, k, n))
        self._fail = np.zeros((b, k, n))
        self._deliv = np.zeros((b, k, n))
        self._csi = np.zeros((b, n, m), dtype=np.float32)
        self._power = np.zeros((b, k, n, m), dtype=np.float32)
        self._state = np.zeros((b, n, l))
        self._est = np.zeros((b, k, n, l))
        self._text: list[list[str]] = [[] for _ in range(k)]
        self._level: list[list[str]] = [[] for _ in range(k)]
        self._rows = 0
        self.rows_sent = 0
        self._static(gain_levels, p_max, about)

    def _static(self, gain_levels, p_max: float, about: str) -> None:
        log, n = self.rec.log, self.n
        sensors = [f"sensor {i}" for i in range(n)]
        for i, p in enumerate(self.labels):
            color = _PALETTE[i % len(_PALETTE)]
            log(f"/avg_sum_mse/{p}", rr.SeriesLines(names=[p], colors=[color], widths=[2.0]),
                static=True)
            log(f"/avg_sum_sq_error/{p}", rr.SeriesLines(names=[f"{p} actual |x̂-x|²"],
                                                         colors=[color], widths=[1.0]),
                static=True)
            log(f"/sum_mse/{p}", rr.SeriesLines(names=[p], colors=[color]), static=True)
            for metric in ("aoi", "mse", "sq_error", "failure_probability"):
                log(f"/{metric}/{p}", rr.SeriesLines(names=sensors), static=True)
            log(f"/delivered/{p}", rr.SeriesPoints(names=sensors, marker_sizes=[2.0] * n),
                static=True)
            log(f"/allocation/{p}", rr.Tensor.from_fields(value_range=[0.0, p_max]),
                static=True)
        for s, l in enumerate(self.dims):
            comps = [f"x[{j}]" for j in range(l)]
            log(f"/state/s{s}/true", rr.SeriesLines(names=[f"true {c}" for c in comps],
                                                   colors=[_TRUE_COLOR] * l, widths=[1.0] * l),
                static=True)
            for i, p in enumerate(self.labels):
                log(f"/state/s{s}/{p}", rr.SeriesLines(
                    names=[f"{p} {c}" for c in comps],
                    colors=[_PALETTE[i % len(_PALETTE)]] * l, widths=[2.5] * l), static=True)
        g = np.log10(np.asarray(gain_levels, dtype=np.float64))
        log("/csi", rr.Tensor.from_fields(value_range=[float(g.min()), float(g.max())]),
            static=True)
        if about:
            log("/about", rr.TextDocument(about, media_type="text/markdown"), static=True)

    def add(self, record, avg_mse: np.ndarray, avg_sq_error: np.ndarray) -> None:
        """Buffer one :class:`clients.world.SlotRecord` and the running averages (K,)."""
        i = self._rows
        self._slot[i] = record.slot
        self._avg[i], self._avg_sq[i] = avg_mse, avg_sq_error
        self._sum[i] = record.mse.sum(-1)
        self._aoi[i], self._mse[i], self._sq[i] = record.aoi, record.mse, record.sq_error
        self._fail[i] = np.where(record.scheduled, record.failure, np.nan)
        self._deliv[i] = np.where(record.delivered, np.arange(self.n), np.nan)
        with np.errstate(divide="ignore"):
            self._csi[i] = np.log10(record.csi)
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
        """Send the buffered rows (one ``send_columns`` per entity)."""
        b = self._rows
        if b == 0:
            return
        send = self.rec.send_columns
        index = [rr.TimeColumn("slot", sequence=self._slot[:b])]

        def scalars(path, values):
            send(path, indexes=index, columns=[scalar_column(values)])

        for k, p in enumerate(self.labels):
            scalars(f"/avg_sum_mse/{p}", self._avg[:b, k])
            scalars(f"/avg_sum_sq_error/{p}", self._avg_sq[:b, k])
            scalars(f"/sum_mse/{p}", self._sum[:b, k])
            scalars(f"/aoi/{p}", self._aoi[:b, k])
            scalars(f"/mse/{p}", self._mse[:b, k])
            scalars(f"/sq_error/{p}", self._sq[:b, k])
            scalars(f"/failure_probability/{p}", self._fail[:b, k])
            scalars(f"/delivered/{p}", self._deliv[:b, k])
            send(f"/events/{p}", indexes=index,
                 columns=rr.TextLog.columns(text=self._text[k], level=self._level[k]))
            send(f"/allocation/{p}", indexes=index,
                 columns=[tensor_column(self._power[:b, k], ["sensor", "channel"])])
            self._text[k], self._level[k] = [], []
        send("/csi", indexes=index, columns=[tensor_column(self._csi[:b], ["sensor", "channel"])])
        for s, l in enumerate(self.dims):
            scalars(f"/state/s{s}/true", self._state[:b, s, :l])
            for k, p in enumerate(self.labels):
                scalars(f"/state/s{s}/{p}", self._est[:b, k, s, :l])
        self.rows_sent += b
        self._rows = 0

    def close(self) -> None:
        """Flush, then close the sink (writes the .rrd footer)."""
        self.flush()
        self.rec.flush()
        self.rec.disconnect()


def _event_line(record, k: int) -> tuple[str, str]:
    """One slot's decoding outcome for policy k: (text, level)."""
    sched = np.flatnonzero(record.scheduled[k])
    if sched.size == 0:
        return f"slot {record.slot}: nothing scheduled", "DEBUG"
    ok = [int(n) for n in sched if record.delivered[k, n]]
    bad = [int(n) for n in sched if not record.delivered[k, n]]
    text = f"slot {record.slot}: decoded " + (", ".join(f"s{n}" for n in ok) or "none")
    if bad:
        text += "; lost " + ", ".join(f"s{n} (p_fail {record.failure[k, n]:.2g})" for n in bad)
        return text, "WARN"
    return text, "INFO"

"""Drive the allocation service slot by slot around a simulated world, and log it to rerun.

Usage::

    python clients/simulate.py --url http://127.0.0.1:8000 [--model ID] [--policy P]
        [--slots T] [--seed S] [--save trace.rrd | --connect [GRPC_URL] | --spawn | --no-rerun]
        [--compare greedy,round_robin] [--json]

It fetches the model's card (its system spec) from the service, then in every slot sends the
AoI and CSI of the simulated system to the service, plays the returned allocation in the world
(:mod:`clients.world`: plants, Kalman filters, Markov channels, decoding drawn with the exact
``core.access`` probabilities, the remote estimator, AoI) and logs the slot to rerun
(:mod:`clients.recording`). Every compared policy runs on the same seed in lockstep: the same
channel path, plant and sensor noise and decoding draws (common random numbers).

Exit status: 0 on success; 1 bad input; 2 usage (argparse); 3 service unreachable;
4 service rejected a request / unknown model / invalid answer; 5 card and spec disagree;
6 rerun viewer unreachable; 130 interrupted (the partial summary is printed). Every error is
one ``error: ...`` line on stderr; ``SIMULATE_DEBUG=1`` re-raises unexpected ones (bugs).
"""

from __future__ import annotations

if __package__ in (None, ""):  # run as a script: import the repo's packages, not clients/*
    import os as _os
    import sys as _sys

    _sys.path[0] = _os.path.dirname(_os.path.dirname(_os.path.abspath(__file__)))
    import clients  # noqa: F401  (before numpy: single-threaded BLAS, see clients/__init__)

import argparse
import contextlib
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import numpy as np

from clients.api import (DEFAULT_MODEL, EXIT_ERROR, EXIT_INTERRUPTED, ClientError, RemotePolicy,
                         ServiceClient, check_card, choose_model)
from clients.world import World
from core.evaluate import CI_BATCHES, batch_means_half_width
from core.policies import ACTOR, BASELINES, lower_bounds

DEFAULT_URL = "http://127.0.0.1:8000"


# ------------------------------------------------------------------------------ the loop
@dataclass
class Results:
    """Per-slot sums and per-sensor tallies of a run (K policies, T slots played)."""

    names: list[str]
    sources: list[str]
    n_sensors: int
    sum_mse: np.ndarray  # (T, K) covariance-trace sum MSE of each slot
    sum_sq_error: np.ndarray  # (T, K) actual sum squared error of each slot
    latency_ms: np.ndarray  # (T, K), NaN for local policies
    aoi_sum: np.ndarray  # (K, N)
    delivered: np.ndarray  # (K, N) slots in which sensor n got through
    scheduled: np.ndarray  # (K, N) slots in which sensor n was scheduled
    failure_mismatch: np.ndarray  # (K,) max |service failure prob - core.access|, NaN local
    digest: str = ""
    slots: int = 0
    elapsed_s: float = 0.0
    interrupted: bool = False

    @classmethod
    def empty(cls, policies, n_sensors: int, slots: int) -> Results:
        k = len(policies)
        return cls(names=[p.name for p in policies],
                   sources=[getattr(p, "source", "local") for p in policies],
                   n_sensors=n_sensors, sum_mse=np.zeros((slots, k)),
                   sum_sq_error=np.zeros((slots, k)), latency_ms=np.full((slots, k), np.nan),
                   aoi_sum=np.zeros((k, n_sensors)),
                   delivered=np.zeros((k, n_sensors), dtype=np.int64),
                   scheduled=np.zeros((k, n_sensors), dtype=np.int64),
                   failure_mismatch=np.full(k, np.nan))


def simulate(world: World, policies, slots: int, recorder=None, progress: bool = False,
             results: Results | None = None) -> Results:
    """Play ``slots`` slots with ``policies`` (objects with ``name`` and
    ``allocate(aoi (N,), csi (N, M), slot) -> Allocation``) in lockstep on ``world``.

    A KeyboardInterrupt ends the run early: the slots played so far are returned with
    ``interrupted`` set. :class:`clients.api.ClientError` propagates (after the slots played
    are stored in ``results``, when given).
    """
    k, n = len(policies), world.n_sensors
    if k != world.n_policies:
        raise ValueError(f"policies: the world simulates {world.n_policies}, got {k}")
    res = results if results is not None else Results.empty(policies, n, slots)
    digest = hashlib.sha256()
    total_mse, total_sq = np.zeros(k), np.zeros(k)
    bar = _progress(slots, progress)
    start = time.perf_counter()
    try:
        for t in range(slots):
            aoi, csi = world.observe()
            allocations = []
            for i, policy in enumerate(policies):
                allocations.append(policy.allocate(aoi[i], csi, world.slot))
                if policy.latency_ms is not None:
                    res.latency_ms[t, i] = policy.latency_ms
            record = world.step(allocations)
            for i, policy in enumerate(policies):
                if policy.failure is not None:
                    gap = float(np.max(np.abs(policy.failure - record.failure[i])))
                    res.failure_mismatch[i] = np.fmax(res.failure_mismatch[i], gap)
            res.sum_mse[t] = record.mse.sum(-1)
            res.sum_sq_error[t] = record.sq_error.sum(-1)
            total_mse += res.sum_mse[t]
            total_sq += res.sum_sq_error[t]
            res.aoi_sum += record.aoi
            res.delivered += record.delivered
            res.scheduled += record.scheduled
            for a in (record.aoi, record.delivered, record.sq_error, record.power):
                digest.update(np.ascontiguousarray(a).tobytes())
            res.slots = t + 1
            if recorder is not None:
                recorder.add(record, total_mse / (t + 1), total_sq / (t + 1))
            if bar is not None:
                bar.update(1)
                if t % 50 == 49 or t == slots - 1:
                    bar.set_postfix_str(" ".join(
                        f"{p.name}={v:.4g}" for p, v in zip(policies, total_mse / (t + 1))))
    except KeyboardInterrupt:
        res.interrupted = True
    finally:
        res.elapsed_s = time.perf_counter() - start
        res.digest = digest.hexdigest()
        if bar is not None:
            bar.close()
    return res


def _progress(total: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="slot", file=sys.stderr, dynamic_ncols=True, leave=False,
                mininterval=0.25)


# ------------------------------------------------------------------------------ summary
def _mean_ci(x: np.ndarray):
    """Mean and 95 % interval over CI_BATCHES batch means (core.evaluate's); no interval for
    runs shorter than two slots per batch, or where it is not finite."""
    mean = float(x.mean()) if x.size else float("nan")
    if x.size < 2 * CI_BATCHES:
        return mean, None
    half = batch_means_half_width(x, CI_BATCHES)
    if not math.isfinite(half):
        return mean, None
    return mean, [mean - half, mean + half]


def _finite(x: float):
    return x if (x is not None and math.isfinite(x)) else None


def summarize(res: Results, **context) -> dict:
    """The machine-readable summary (what ``--json`` prints)."""
    t = res.slots
    out = dict(context)
    out.update(slots=t, elapsed_s=round(res.elapsed_s, 3),
               slots_per_s=round(t / res.elapsed_s, 1) if res.elapsed_s > 0 else None,
               interrupted=res.interrupted, trace_digest=res.digest, policies=[])
    for k, name in enumerate(res.names):
        mse, mse_ci = _mean_ci(res.sum_mse[:t, k])
        sq, sq_ci = _mean_ci(res.sum_sq_error[:t, k])
        lat = res.latency_ms[:t, k]
        lat = lat[np.isfinite(lat)]
        scheduled = int(res.scheduled[k].sum())
        entry = {
            "name": name,
            "source": res.sources[k],
            "avg_sum_mse": _finite(mse),
            "avg_sum_mse_ci95": mse_ci,
            "avg_sum_sq_error": _finite(sq),
            "avg_sum_sq_error_ci95": sq_ci,
            "mean_aoi": float(res.aoi_sum[k].sum() / max(1, t * res.n_sensors)),
            "mean_aoi_per_sensor": (res.aoi_sum[k] / max(1, t)).round(4).tolist(),
            "deliveries_per_slot": float(res.delivered[k].sum() / max(1, t)),
            "delivery_rate": float(res.delivered[k].sum() / scheduled) if scheduled else None,
            "delivery_rate_per_sensor": (res.delivered[k] / max(1, t)).round(4).tolist(),
            "latency_ms": None if lat.size == 0 else {
                "p50": round(float(np.percentile(lat, 50)), 3),
                "p99": round(float(np.percentile(lat, 99)), 3),
                "mean": round(float(lat.mean()), 3)},
            "max_failure_probability_mismatch": _finite(float(res.failure_mismatch[k])),
        }
        out["policies"].append(entry)
    return out


def _console(stderr: bool = False):
    """A rich console; 120 columns when not writing to a terminal (pipes, logs, CI)."""
    from rich.console import Console

    stream = sys.stderr if stderr else sys.stdout
    return Console(stderr=stderr, highlight=False,
                   width=None if stream.isatty() else 120)


def _fmt(x, ci=None) -> str:
    if x is None:
        return "diverged"
    text = f"{x:.4g}"
    if ci:
        text += f" ±{(ci[1] - ci[0]) / 2:.2g}"
    return text


def print_summary(summary: dict, console=None) -> None:
    """The summary as a rich table (one row per policy)."""
    from rich.table import Table

    console = console or _console()
    title = (f"model {summary.get('model')} (scenario {summary.get('scenario')}, "
             f"N={summary.get('n_sensors')}, M={summary.get('n_channels')}): "
             f"{summary['slots']} slots, seed {summary.get('seed')}")
    table = Table(title=title, title_justify="left")
    table.add_column("policy")
    for col in ("sum MSE (trace)", "sum MSE (actual)", "mean AoI", "decoded/slot", "success",
                "p50 ms", "p99 ms"):
        table.add_column(col, justify="right")
    for p in summary["policies"]:
        lat = p["latency_ms"]
        table.add_row(
            p["name"], _fmt(p["avg_sum_mse"], p["avg_sum_mse_ci95"]),
            _fmt(p["avg_sum_sq_error"], p["avg_sum_sq_error_ci95"]),
            f"{p['mean_aoi']:.3f}", f"{p['deliveries_per_slot']:.3f}",
            "-" if p["delivery_rate"] is None else f"{100 * p['delivery_rate']:.1f} %",
            "-" if lat is None else f"{lat['p50']:.2f}",
            "-" if lat is None else f"{lat['p99']:.2f}")
    console.print(table)
    sources = ", ".join(f"{p['name']}: {p['source']}" for p in summary["policies"])
    notes = [f"Policies: {sources}.",
             "sum MSE: average over slots of sum_n Tr(f^tau_n(P_bar_n)) (trace) and of "
             "sum_n |x_hat_n - x_n|^2 (actual), ± the half width of a 95 % interval over "
             f"{CI_BATCHES} batch means. success: decoded / scheduled packets. Latency: "
             "client-side round trip (one keep-alive HTTP/1.1 connection)."]
    if summary.get("floor") is not None:
        notes.append(f"No policy can go below sum_n Tr(f(P_bar_n)) = {summary['floor']:.4g}.")
    if summary.get("slots_per_s"):
        notes.append(f"{summary['slots_per_s']:.0f} slots/s ({summary['elapsed_s']:.1f} s).")
    console.print("[dim]" + " ".join(notes) + "[/dim]", highlight=False)
    for p in summary["policies"]:
        gap = p.get("max_failure_probability_mismatch")
        if gap is not None and gap > 1e-6:
            console.print(f"[yellow]warning: {p['name']}: the service's failure probabilities "
                          f"differ from core.access by up to {gap:.3g} (different versions?)"
                          "[/yellow]")


# ------------------------------------------------------------------------------ the CLI
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python clients/simulate.py",
        description="Simulate plants, sensors and Markov channels around the allocation "
                    "service, slot by slot; compare policies on the same randomness; log the "
                    "run to rerun.")
    p.add_argument("--url", default=DEFAULT_URL, help=f"service base URL (default {DEFAULT_URL})")
    p.add_argument("--model", help=f"model id (default: {DEFAULT_MODEL}, the demo's, where "
                   "served, else the only model served)")
    p.add_argument("--policy", default=ACTOR,
                   help=f"policy to run: {ACTOR} (the model's trained policy, default) or a "
                        f"baseline: {', '.join(BASELINES)}")
    p.add_argument("--compare", default="",
                   help="comma-separated policies to run beside it on the same seed, e.g. "
                        "greedy,round_robin (or actor)")
    p.add_argument("--slots", type=int, default=1000, help="slots to simulate (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="seed of every random stream (default 0)")
    sink = p.add_mutually_exclusive_group()
    sink.add_argument("--save", metavar="FILE.rrd", help="write the rerun recording to FILE")
    sink.add_argument("--connect", nargs="?", const="rerun+http://127.0.0.1:9876/proxy",
                      metavar="GRPC_URL", help="stream to a running rerun viewer (default "
                      "rerun+http://127.0.0.1:9876/proxy)")
    sink.add_argument("--spawn", action="store_true", help="start a rerun viewer and stream to it")
    sink.add_argument("--no-rerun", action="store_true", help="do not log to rerun at all")
    p.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--retries", type=int, default=4,
                   help="retries of a request that cannot reach the service, with exponential "
                        "backoff from 0.25 s (default 4)")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds per request (default 10)")
    p.add_argument("--api-key", default=os.environ.get("ALLOCATOR_API_KEY"),
                   help="bearer token, when the service requires one (default: "
                        "$ALLOCATOR_API_KEY)")
    p.add_argument("--flush-every", type=int, default=None,
                   help="slots buffered per rerun send_columns batch (default: the number of "
                        "logged entities, 64..512)")
    return p


def _policy_names(primary: str, compare: str) -> list[str]:
    names = [primary] + [c.strip() for c in compare.split(",") if c.strip()]
    out = []
    for name in names:
        name = ACTOR if name in ("model", "ppo") else name
        if name not in (ACTOR, *BASELINES):
            raise ClientError(f"unknown policy {name!r}: use {ACTOR} or one of "
                              f"{', '.join(BASELINES)}")
        if name not in out:
            out.append(name)
    return out


def _about(model_id: str, scenario: int, names: list[str], seed: int, anchor: float,
           floor: float, bound: float) -> str:
    from clients.recording import DOOMED, POWER_SPAN_DB, POWER_STEP_DB, WINDOW

    return (
        f"# Remote estimation: model `{model_id}`, scenario {scenario}\n\n"
        f"Policies (same seed {seed}, common random numbers): {', '.join(names)}. The views "
        f"compare {names[0]} with the best of the others (the *rival*); the league table "
        "ranks every policy.\n\n"
        "- **sum MSE**: sum over sensors of Tr(f^tau(P_bar)), the expected squared error of the "
        "remote estimate at the start of the slot (what the policy decides on); "
        "**actual**: |x_hat - x|^2 of the simulated estimate. Their running averages agree up "
        "to noise (the *Check* tab: thick the trace, thin the actual).\n"
        f"- **excess**: sum MSE minus the floor sum_n J_n(1) = {floor:.6g}, the cost when every "
        f"packet gets through; the **bound** ({bound:.6g}) is the best known lower bound on "
        "the long-run average (the floor itself outside scenario 1). The curves show the two "
        "compared policies; the league table has them all.\n"
        "- **League table**: gaps to the best are paired over the same slots, so their 95 % "
        "interval is that of the mean per-slot difference; two policies that send and "
        "deliver the same packets in every slot tie exactly and are named so.\n"
        f"- **Every packet** (last {WINDOW} slots; scroll to zoom out): one lane per sensor of "
        f"each of the two; green decoded, orange lost, red lost although sent with a failure "
        f"probability of {DOOMED:g} or more (a packet that never had a chance); darker is "
        f"less power, in {POWER_STEP_DB:g} dB steps; a gap is a slot the sensor did not send. "
        "Hover a cell for its power.\n"
        "- **AoI**: slots since the sensor's last delivered packet (1 = delivered last slot). "
        "Colours: one per sensor, the same in every view (the *Sensors* key, the heatmaps' "
        "row labels).\n"
        "- **Heatmaps** (rows: sensors, columns: channels): channel power gain in dB; transmit "
        f"power in dBm in {POWER_STEP_DB:g} dB steps down to {POWER_SPAN_DB:g} dB below p_max, "
        "black = off. Hover a cell for its value.\n"
        "- **Estimates**: the plants are open-loop unstable, so the true state (lines) is drawn "
        f"in a frame re-anchored to 0 whenever |x| exceeds {anchor:g} (the line breaks there); "
        "the estimates (× the first policy, ○ the rival) are x + (x_hat - x) in the same frame "
        "(the error is exact).\n"
        "- **Decoding log**: one line per slot; WARN when a packet is lost, ERROR when every "
        "scheduled packet of the slot is lost.\n")


def run(argv=None, *, console=None) -> int:
    """The CLI; returns the exit status (``main`` exits with it)."""
    args = _parser().parse_args(argv)
    with _single_threaded_blas():
        return _run(args, console)


def _run(args: argparse.Namespace, console=None) -> int:
    out = console or _console()
    recorder = None
    try:
        if args.slots < 1:
            raise ClientError("--slots: must be >= 1")
        names = _policy_names(args.policy, args.compare)
        with ServiceClient(args.url, retries=args.retries, timeout=args.timeout,
                           api_key=args.api_key) as client:
            client.health()
            model_id = choose_model(client.models(), args.model)
            card = client.card(model_id)
            scenario, spec = check_card(card, model_id)
            policies = _remote_policies(names, client, model_id, scenario, spec)
            world = World.from_spec(spec, scenario, n_policies=len(policies), seed=args.seed)
            recorder, target = (None, None) if args.no_rerun else _recorder(
                args, model_id, scenario, spec, world, [p.name for p in policies])
            res = Results.empty(policies, spec.n_sensors, args.slots)
            try:
                simulate(world, policies, args.slots, recorder,
                         progress=not (args.no_progress or args.json) and sys.stderr.isatty(),
                         results=res)
            except ClientError as exc:
                saved = f"; the slots played are in {target}" if recorder and args.save else ""
                raise ClientError(f"{exc} (after {res.slots} slot{'s' * (res.slots != 1)}"
                                  f"{saved})", exc.code, status=exc.status,
                                  detail=exc.detail) from None
        if recorder is not None:
            recorder.close()
            recorder = None
        summary = summarize(res, model=model_id, scenario=scenario, n_sensors=spec.n_sensors,
                            n_channels=spec.n_channels, seed=args.seed, url=args.url,
                            floor=float(world.costs.floor()), recording=target)
        _report(args, summary, target, out)
        if res.interrupted:
            print(f"interrupted after {res.slots} slots", file=sys.stderr, flush=True)
            return EXIT_INTERRUPTED
        return 0
    except ClientError as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)  # one line, never wrapped
        return exc.code
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr, flush=True)
        return EXIT_INTERRUPTED
    except Exception as exc:  # a bug, not a user error: still one line (traceback on demand)
        if os.environ.get("SIMULATE_DEBUG"):
            raise
        print(f"error: unexpected {type(exc).__name__}: {' '.join(str(exc).split())} "
              "(SIMULATE_DEBUG=1 shows the traceback)", file=sys.stderr, flush=True)
        return EXIT_ERROR
    finally:
        if recorder is not None:
            try:
                recorder.close()
            except Exception:  # never hide the real error behind a logging one
                pass


def _remote_policies(names, client: ServiceClient, model_id: str, scenario: int,
                     spec) -> list[RemotePolicy]:
    """One RemotePolicy per name; the model's actor is labelled ``actor``, as the service's
    ``?policy=`` names it (its card's ``policy`` says how it was made)."""
    shape = (scenario, spec.n_sensors, spec.n_channels, spec.radio.p_max_w)
    return [RemotePolicy(ACTOR, client, model_id, *shape) if name == ACTOR
            else RemotePolicy(name, client, model_id, *shape, baseline=name) for name in names]


def _recorder(args, model_id: str, scenario: int, spec, world: World, labels: list[str]):
    """The rerun recorder of the run's sink and the target to name: a file, a URL or the
    spawned viewer."""
    from clients import recording

    if args.connect:
        sink, target = "connect", args.connect
    elif args.spawn:
        sink, target = "spawn", None
    else:
        sink, target = "save", args.save or _default_path(model_id, args.seed)
    floor = world.costs.floor()
    bound = max(lower_bounds(spec, scenario, world.costs).values())
    recorder = recording.Recorder(
        recording.open_recording(sink, target), labels, spec.n_sensors, spec.n_channels,
        world.state_dims, spec.gain_levels_array, spec.radio.p_max_w, floor, bound,
        about=_about(model_id, scenario, labels, args.seed, world.anchor_bound, floor, bound),
        flush_every=args.flush_every)
    return recorder, target or "spawned viewer"


def _report(args, summary: dict, target: str | None, out) -> None:
    """The summary as JSON on stdout, or the table and where the recording went."""
    if args.json:
        print(json.dumps(summary, allow_nan=False), file=sys.stdout, flush=True)
        return
    print_summary(summary, out)
    if args.connect:
        out.print(f"streamed to the rerun viewer at {target}", highlight=False)
    elif target and not args.spawn:
        from clients.recording import viewer_command
        out.print(f"rerun recording: {target}\nopen it with:    {viewer_command()} {target}",
                  highlight=False)


def _single_threaded_blas():
    """threadpoolctl's BLAS limit to one thread when it is installed (numpy may already have
    started its pools, e.g. in tests, so the environment variables come too late)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(1, user_api="blas")


def _default_path(model_id: str, seed: int) -> str:
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in model_id)
    return str(Path("runs") / f"simulate-{safe}-seed{seed}-{stamp}.rrd")


def main(argv=None) -> None:
    sys.exit(run(argv))


if __name__ == "__main__":
    main()

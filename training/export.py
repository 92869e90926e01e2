"""Export a trained actor to ``models/<id>/actor.onnx`` + ``card.json`` (DESIGN, "The artifacts").

::

    python -m training.export --scenario 3                               # trains (10,5) first
    python -m training.export --scenario 1 --sensors 20 --channels 10 --recipe paper
    python -m training.export --checkpoint runs/s3-n10-m5/checkpoint.pt  # exports a run
    python -m training.export --checkpoint runs/generalist-s3/checkpoint.pt  # a generalist
    python -m training.export --generalist models/generalist-s3 --system plant.json --scenario 3

The graph takes ``aoi`` float32 [batch, N] and ``csi`` float32 [batch, N, M] (raw power
gains) and returns ``action`` float32 [batch, D], the mean of the virtual action; the
observation normalisation is inside it, the batch axis is dynamic, the weights are embedded
(one self-contained file). Before anything is written, onnxruntime is checked against torch on
random states (max abs difference <= 1e-5) and ``onnx.checker`` (full check) must pass; the
evaluation of the card is run on the ONNX session itself, i.e. on exactly what is shipped.
The model folder is written whole or not at all (``core.bake.write_model``); an existing id
is refused unless ``--force``.

A generalist checkpoint (``--generalist`` training) is exported to ``models/generalist-sS``: a
graph that also takes ``core.features``' constants as inputs, with N and M symbolic. ``--generalist
SOURCE --system FILE`` bakes it (``core.bake``; SOURCE: such a folder or a generalist checkpoint)
into an ordinary artifact for that system, without training, and evaluates it like any card.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from core import __version__
from core.cli import user_errors
from core.artifact import (ACTOR_FILE, CARD_FILE, KIND, Card, GeneralistCard, check_actor_io,
                           check_model_id, open_session, write_model)
from core.bake import bake, baked_card, baked_id
from core.features import TAU_CAP
from core.policies import virtual_action_policy
from core.spec import SystemSpec
from training.common import (FORMAT_VERSION, generalist_id, is_hard,
                             model_id,
                             set_torch_threads)
from training import recipes

#: The largest |onnxruntime - torch| an export accepts on the actions (each in [-1, 1]): the
#: two sum in different orders in float32, and a prior near saturation (its atanh) amplifies
#: that rounding; a wrong graph is off by tenths.
TOLERANCE = 1e-4
OPSET = 20


class DeployedActor(nn.Module):
    """(aoi [B, N], csi [B, N, M]) -> action [B, D]: the actor's mean, normalisation included."""

    def __init__(self, actor: nn.Module):
        super().__init__()
        self.actor = actor

    def forward(self, aoi: torch.Tensor, csi: torch.Tensor) -> torch.Tensor:
        return self.actor.mean(aoi, csi)


class GeneralistGraph(nn.Module):
    """(aoi, csi, log_urgency [N, TAU_CAP + 1], gain_norm [2], radio [3][, next_ok [N, M, H],
    log_levels [H]]) -> action [B, D]: a "pairs" actor's mean on the system whose constants
    (``core.features``, those the actor reads) are given."""

    def __init__(self, actor: nn.Module):
        super().__init__()
        self.actor = actor

    def forward(self, aoi, csi, log_urgency, gain_norm, radio, next_ok=None,
                log_levels=None) -> torch.Tensor:
        constants = (log_urgency, gain_norm, radio)
        if next_ok is not None:
            constants += (next_ok, log_levels)
        return self.actor.mean(aoi, csi, constants)


def random_states(spec: SystemSpec, batch: int, rng: np.random.Generator, aoi_max: int = 60):
    """Random (aoi, csi) float32 states: AoI in 0..aoi_max, gains drawn from the spec's levels
    and, for half of the entries, log-uniformly between them (any positive gain is valid)."""
    n, m = spec.n_sensors, spec.n_channels
    aoi = rng.integers(0, aoi_max + 1, size=(batch, n)).astype(np.float32)
    levels = spec.gain_levels_array
    csi = levels[rng.integers(0, levels.size, size=(batch, n, m))]
    lo, hi = np.log10(levels.min()), np.log10(levels.max())
    smooth = 10.0 ** rng.uniform(lo - 1, hi + 1, size=(batch, n, m))
    csi = np.where(rng.random((batch, n, m)) < 0.5, csi, smooth).astype(np.float32)
    return aoi, csi


def to_onnx_bytes(actor: nn.Module, n_sensors: int, n_channels: int) -> bytes:
    """The ONNX model of ``DeployedActor(actor)`` as one self-contained protobuf."""
    return graph_onnx_bytes(DeployedActor(actor), n_sensors, n_channels)


def graph_onnx_bytes(graph: nn.Module, n_sensors: int, n_channels: int) -> bytes:
    """The ONNX model of ``graph(aoi [B, N], csi [B, N, M]) -> action [B, D]`` (batch
    symbolic) as one self-contained protobuf."""
    example = (torch.ones(3, n_sensors), torch.full((3, n_sensors, n_channels), 1e-4))
    batch = torch.export.Dim("batch", min=1, max=1_000_000)
    return onnx_bytes(graph.eval(), example, {"aoi": {0: batch}, "csi": {0: batch}})


def generalist_onnx_bytes(actor: nn.Module) -> bytes:
    """The ONNX model of ``GeneralistGraph(actor)``: batch, N and M symbolic (and H, the gain
    levels, with next-slot features); its inputs are ``aoi``, ``csi`` and the constants the
    actor reads (``actor.features.names``)."""
    batch = torch.export.Dim("batch", min=1, max=1_000_000)
    n, m = torch.export.Dim("n", min=1, max=100_000), torch.export.Dim("m", min=1, max=10_000)
    levels = torch.export.Dim("levels", min=1, max=10_000)
    consts = dict(zip(actor.features.names, actor.features.constants()))
    example = {"aoi": torch.ones(3, 7), "csi": torch.full((3, 7, 4), 1e-4),
               "log_urgency": torch.zeros(7, TAU_CAP + 1), "gain_norm": consts["gain_norm"],
               "radio": consts["radio"], "next_ok": torch.full((7, 4, 5), 0.5),
               "log_levels": torch.linspace(-8.0, -1.0, 5)}
    shapes = {"aoi": {0: batch, 1: n}, "csi": {0: batch, 1: n, 2: m}, "log_urgency": {0: n},
              "gain_norm": None, "radio": None, "next_ok": {0: n, 1: m, 2: levels},
              "log_levels": {0: levels}}
    names = ("aoi", "csi", *actor.features.names)
    return onnx_bytes(GeneralistGraph(actor).eval(), tuple(example[k] for k in names),
                       {k: shapes[k] for k in names})


#: What torch's exporter says of every export of these graphs, none of it actionable: the
#: batch axis (and N) named twice in the dynamic shapes, and its own deprecated pytree use.
_EXPORT_NOISE = (r"# The axis name: \w+ will not be used", r".*LeafSpec.* is deprecated")


def onnx_bytes(module: nn.Module, example: tuple, dynamic_shapes: dict) -> bytes:
    """``module`` exported (dynamo, opset :data:`OPSET`) as one self-contained protobuf: inputs
    named as ``dynamic_shapes``' keys, in order, output ``action``."""
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        for message in _EXPORT_NOISE:
            warnings.filterwarnings("ignore", message=message)
        path = Path(tmp) / "actor.onnx"
        torch.onnx.export(module, example, str(path), input_names=list(dynamic_shapes),
                          output_names=["action"], opset_version=OPSET, dynamo=True,
                          dynamic_shapes=dynamic_shapes, external_data=False, verbose=False)
        extra = [p.name for p in Path(tmp).iterdir() if p.name != "actor.onnx"]
        if extra:
            raise RuntimeError(f"export wrote external files {extra}; expected one file")
        return path.read_bytes()


def check_contract(data: bytes, spec: SystemSpec):
    """onnx.checker (full) + the artifact contract (``core.artifact.check_actor_io``, batch
    axis symbolic); returns an onnxruntime session."""
    import onnx
    onnx.checker.check_model(onnx.load_from_string(data), full_check=True)
    session = open_session(data)
    try:
        check_actor_io(session, spec.n_sensors, spec.n_channels, None, symbolic_batch=True)
    except ValueError as exc:
        raise ValueError(f"ONNX: {exc}") from None
    return session


def check_onnx(data: bytes, actor: nn.Module, spec: SystemSpec, **kwargs) -> float:
    """:func:`check_graph` of the policy network ``actor`` (``DeployedActor(actor)``)."""
    return check_graph(data, DeployedActor(actor), spec, **kwargs)


def check_graph(data: bytes, graph: nn.Module, spec: SystemSpec, *, batches=(1, 7, 256),
                seed: int = 0, scale: float = 1.0, relative: bool = False) -> float:
    """:func:`check_contract` + onnxruntime vs ``graph(aoi, csi)`` in torch on random states;
    returns max |diff| in units of ``scale`` (the outputs' own: 1 for actions in [-1, 1]), or
    with ``relative`` of ``max(|torch's output|, scale)`` (outputs spanning magnitudes)."""
    sess = check_contract(data, spec)
    rng = np.random.default_rng(seed)
    worst = 0.0
    module = graph.eval()
    for b in batches:
        aoi, csi = random_states(spec, b, rng)
        got = sess.run(["action"], {"aoi": aoi, "csi": csi})[0]
        with torch.no_grad():
            want = module(torch.from_numpy(aoi), torch.from_numpy(csi)).numpy()
        if got.shape != want.shape or got.dtype != np.float32:
            raise ValueError(f"ONNX output: {got.shape} {got.dtype}, torch {want.shape}")
        unit = np.maximum(np.abs(want), scale) if relative else scale
        worst = max(worst, float((np.abs(got - want) / unit).max()))
    if not worst <= TOLERANCE:
        raise ValueError(f"onnxruntime differs from torch by {worst:.3g} > {TOLERANCE:g}")
    return worst


def _training_summary(cfg, run_dir: Path | None) -> dict:
    summary = {"algo": "ppo", "config": cfg.to_dict()}
    log = None if run_dir is None else run_dir / "metrics.jsonl"
    if log is not None and log.exists():
        rows = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
        start_s = max([r["bc_s"] for r in rows if "bc_s" in r], default=0.0)
        rows = [r for r in rows if "avg_sum_mse" in r]  # PPO updates, not expert-start records
        if start_s:
            summary["expert_start_s"] = round(float(start_s), 1)
        if rows:
            tail = rows[-max(1, len(rows) // 20):]
            summary.update({
                "updates": rows[-1]["update"], "episodes": rows[-1]["episodes"],
                "slots": rows[-1]["slots"],
                "final_avg_sum_mse_train": float(np.mean([r["avg_sum_mse"] for r in tail])),
                "wall_s": round(float(start_s + sum(r["update_s"] for r in rows)), 1)})
    return summary


def verdict(evaluation: dict) -> str:
    """One honest sentence on how the actor (results key ``ppo``: a PPO actor, a critic through
    the ``value`` mapping, a baked generalist) compares with the baselines and the bound.

    Means may be the JSON-safe strings "inf" / "nan" of a diverging actor."""
    res, best = evaluation["results"], evaluation["best_baseline"]
    ppo, b, rr = (float(res[k]["mean"]) for k in ("ppo", best, "round_robin"))
    bound = max(evaluation["lower_bounds"].values())
    rel = (ppo - b) / b
    if abs(rel) < 5e-5:  # what would print as 0.00%
        head = f"The actor ties the best baseline ({best}, {b:.3f})"
    elif rel < 0:
        head = f"The actor beats the best baseline ({best}, {b:.3f}) by {-100 * rel:.2f}%"
    elif rel <= 0.01:
        head = f"The actor is within 1% of the best baseline ({best}, {b:.3f}): +{100 * rel:.2f}%"
    elif rel <= 0.05:
        head = f"The actor is within 5% of the best baseline ({best}, {b:.3f}): +{100 * rel:.2f}%"
    else:
        head = (f"The actor FALLS SHORT of the best baseline ({best}, {b:.3f}) by "
                f"{100 * rel:.2f}% (more than the 5% target)")
    return (f"{head}; average sum MSE {ppo:.3f} vs round robin {rr:.3f} "
            f"({100 * (ppo - rr) / rr:+.1f}%), {100 * (ppo - bound) / bound:.2f}% above the "
            f"lower bound {bound:.3f}.")


def export(checkpoint, models_dir="models", *, slots: int | None = None, seed: int | None = None,
           num_envs: int | None = None, evaluate: bool = True, model_name: str | None = None,
           baseline_cache=None, replace: bool = False, optimum: str | None = None) -> Path:
    """Export the PPO actor of ``checkpoint`` to ``models_dir/<id>/``; returns the folder.

    ``optimum`` (a small system's): put the exact optimum and the greedy's and the ONNX
    actor's exact costs on the card (``core.optimal.card_optimum``), solves cached in the JSON
    file ``optimum`` ('' = no cache).

    A generalist checkpoint goes to ``models_dir/generalist-sS/`` (:func:`generalist_card`).
    ``FileExistsError`` (before any evaluation) if that model exists and not ``replace``."""
    from training.ppo import load_actor
    set_torch_threads(1)
    actor, cfg, spec = load_actor(checkpoint)
    if cfg.generalist:
        card = generalist_card(actor, cfg, checkpoint, model_name)
        refuse_existing(models_dir, card.id, replace)
        return write_model(models_dir, card.id, generalist_onnx_bytes(actor), card.to_json(),
                           replace=replace)
    recipe = cfg.recipe
    mid = model_name or model_id(cfg.scenario, cfg.n_sensors, cfg.n_channels, cfg.mapping,
                                 recipe, is_hard(spec))
    refuse_existing(models_dir, mid, replace)
    data = to_onnx_bytes(actor, cfg.n_sensors, cfg.n_channels)
    max_diff = check_onnx(data, actor, spec)
    card = Card(
        id=mid, scenario=cfg.scenario, mapping=cfg.mapping, policy="ppo", recipe=recipe,
        actor=_actor_summary(actor, cfg), n_sensors=cfg.n_sensors, n_channels=cfg.n_channels,
        virtual_dim=cfg.action_dim,
        inputs={"aoi": ["batch", cfg.n_sensors], "csi": ["batch", cfg.n_sensors, cfg.n_channels]},
        outputs={"action": ["batch", cfg.action_dim]}, system=spec.model_dump(mode="json"),
        training={**_training_summary(cfg, Path(checkpoint).parent),
                  "selected": getattr(actor, "selected", None)},
        onnx={"opset": OPSET, "max_abs_diff_vs_torch": max_diff, "tolerance": TOLERANCE,
              "normalisation": cfg.obs_norm, "torch": torch.__version__},
        version=__version__, format=FORMAT_VERSION)
    if evaluate:
        card.evaluation = evaluation(data, spec, cfg.scenario, cfg.mapping, slots=slots,
                                     seed=seed, num_envs=num_envs, cache=baseline_cache)
    if optimum is not None:
        card.optimum = onnx_optimum(data, spec, cfg.scenario, cfg.mapping, optimum or None)
    return write_model(models_dir, mid, data, card.to_json(), replace=replace)


def onnx_optimum(data: bytes, spec: SystemSpec, scenario: int, mapping: str, cache):
    """The card's ``optimum`` of the ONNX actor ``data`` (:func:`export`'s ``optimum``)."""
    from core.artifact import Optimum
    from core.optimal import card_optimum
    session = open_session(data)
    policy = virtual_action_policy(
        lambda aoi, csi: session.run(["action"], {"aoi": aoi, "csi": csi})[0], spec, scenario,
        mapping)
    return Optimum(**card_optimum(spec, scenario, policy, cache=cache))


def refuse_existing(models_dir, model_id: str, replace: bool) -> None:
    """Fail early (before the evaluation) where :func:`core.bake.write_model` would at the
    end; the id checked for portability too."""
    check_model_id(model_id)
    if not replace and (Path(models_dir) / model_id).exists():
        raise FileExistsError(f"--id: model {model_id!r} exists in {models_dir}; give --force "
                              "to replace it")


def _actor_summary(actor: nn.Module, cfg) -> dict:
    return {"structure": cfg.actor, "expert_start": cfg.cloning.expert,
            "parameters": sum(p.numel() for p in actor.parameters())}


def evaluation(data: bytes, spec: SystemSpec, scenario: int, mapping: str, *,
               slots: int | None = None, seed: int | None = None, num_envs: int | None = None,
               cache=None) -> dict:
    """The card's ``evaluation``: the ONNX actor ``data`` beside every baseline and the bound
    on the same random numbers (``training.evaluate.evaluate_all``), with a verdict."""
    from training import evaluate as ev
    with tempfile.TemporaryDirectory() as tmp:
        onnx_path = Path(tmp) / "actor.onnx"
        onnx_path.write_bytes(data)
        policy = virtual_action_policy(ev.onnx_mean_fn(onnx_path), spec, scenario, mapping)
        t0 = time.perf_counter()
        report = ev.evaluate_all(
            spec, scenario, {"ppo": policy}, mapping=mapping,
            slots=slots or ev.DEFAULT_SLOTS, seed=ev.DEFAULT_SEED if seed is None else seed,
            num_envs=num_envs or ev.DEFAULT_NUM_ENVS, cache=cache, progress=True)
    return {"slots": report["slots"], "seed": report["seed"], "num_envs": report["num_envs"],
            "results": {k: {"mean": v["mean"], "ci95": v["ci95"]}
                        for k, v in report["results"].items()},
            "lower_bounds": report["lower_bounds"], "best_baseline": report["best_baseline"],
            "comparison": report["comparison"]["ppo"], "verdict": verdict(report),
            "wall_s": round(time.perf_counter() - t0, 1)}


# ------------------------------------------------------------------------- generalists


def generalist_card(actor: nn.Module, cfg, checkpoint,
                    model_name: str | None = None) -> GeneralistCard:
    """The card of a generalist checkpoint's artifact (``kind: "generalist"``, no system).

    ``validation``: the held-out drawn systems of the training's periodic evaluation and the
    selected actor's mean ratio to the greedy on them (``training.generalist``)."""
    from training.generalist import VAL_DRAWS, draw_system
    val = [draw_system(cfg, VAL_DRAWS + k) for k in range(cfg.draws.val_systems)]
    selected = getattr(actor, "selected", None) or {}
    return GeneralistCard.model_validate({
        "id": model_name or generalist_id(cfg.scenario), "kind": KIND,
        "scenario": cfg.scenario, "mapping": cfg.mapping, "policy": "ppo", "recipe": "ours",
        "actor": _actor_summary(actor, cfg),
        "inputs": {"aoi": ["batch", "N"], "csi": ["batch", "N", "M"],
                   "log_urgency": ["N", TAU_CAP + 1], "gain_norm": [2], "radio": [3]},
        "outputs": {"action": ["batch", "D"]},
        "training": {**_training_summary(cfg, Path(checkpoint).parent),
                     "selected": getattr(actor, "selected", None),
                     "checkpoint": str(checkpoint),
                     "systems": {"sensors": list(cfg.draws.sensors_range),
                                 "channels": list(cfg.draws.channels_range),
                                 "scr": list(cfg.draws.scr_range),
                                 "families": list(cfg.draws.families),
                                 "seed": cfg.seed, "generator": "core.spec.generate"}},
        "validation": {
            "systems": [{"n_sensors": v.n_sensors, "n_channels": v.n_channels,
                         "channels": "transition" if is_hard(v) else "paper"} for v in val],
            "ratio_to_greedy": selected.get("eval_det_mse"), "slots": cfg.selection.eval_slots,
            "num_envs": cfg.selection.eval_envs},
        "onnx": {"opset": OPSET, "tolerance": TOLERANCE, "torch": torch.__version__},
        "version": __version__, "format": FORMAT_VERSION,
    })


def read_generalist(source) -> tuple[bytes, GeneralistCard, nn.Module | None]:
    """(generalist graph bytes, its card, the torch actor or None) of a ``models/generalist-sS``
    folder or of a generalist training checkpoint."""
    path = Path(source)
    if path.is_dir():
        try:
            card = json.loads((path / CARD_FILE).read_text())
            data = (path / ACTOR_FILE).read_bytes()
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"--generalist: {source} is not a model folder ({exc})") from None
        if card.get("kind") != KIND:
            raise ValueError(f"--generalist: {source} holds a {card.get('kind', 'per-system')} "
                             "model, not a generalist")
        return data, GeneralistCard.model_validate(card), None
    from training.ppo import load_actor
    actor, cfg, _ = load_actor(path)
    if not cfg.generalist:
        raise ValueError(f"--generalist: {source} is not a generalist checkpoint")
    return generalist_onnx_bytes(actor), generalist_card(actor, cfg, path), actor


def bake_model(source, system, models_dir="models", *, scenario: int | None = None,
               model_name: str | None = None, evaluate: bool = True, slots: int | None = None,
               seed: int | None = None, baseline_cache=None, replace: bool = False) -> Path:
    """Bake the generalist ``source`` for the spec file ``system`` into ``models_dir/<id>/``
    (``FileExistsError`` if that model exists and not ``replace``)."""
    set_torch_threads(1)
    t0 = time.perf_counter()
    data, gcard, actor = read_generalist(source)
    if scenario is not None and scenario != gcard.scenario:
        raise ValueError(f"--scenario {scenario}: {source} is a scenario-{gcard.scenario} "
                         "generalist")
    spec = SystemSpec.load(system)
    baked = bake(data, spec, gcard.scenario, gcard.mapping)
    mid = model_name or baked_id(gcard.id, spec)
    refuse_existing(models_dir, mid, replace)
    card = baked_card(gcard.model_dump(), spec, mid, source=str(source))
    card.baked_from["bake_s"] = round(time.perf_counter() - t0, 3)
    if actor is not None:
        actor.load_system(spec)
        card.onnx = {**card.onnx, "max_abs_diff_vs_torch": check_onnx(baked, actor, spec)}
    else:
        check_contract(baked, spec)
    if evaluate:
        card.evaluation = evaluation(baked, spec, gcard.scenario, gcard.mapping,
                                        slots=slots, seed=seed, cache=baseline_cache)
    return write_model(models_dir, mid, baked, card.to_json(), replace=replace)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m training.export", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", help="PPO checkpoint to export (else: train first)")
    p.add_argument("--generalist", metavar="SOURCE", help="bake this generalist (a models/"
                   "generalist-sS folder or a generalist checkpoint) for --system, no training")
    p.add_argument("--models", default="models", help="models folder")
    p.add_argument("--id", dest="model_name", help="model id (default: DESIGN's id)")
    p.add_argument("--force", action="store_true", help="replace a model of that id (by "
                   "default an existing id is refused, before training's export step)")
    p.add_argument("--slots", type=int, default=None, help="evaluation slots (10,000)")
    p.add_argument("--eval-seed", type=int, default=None)
    p.add_argument("--no-eval", action="store_true", help="skip the card's evaluation")
    p.add_argument("--baseline-cache", default="runs/baseline_cache.json",
                   help="JSON cache of baseline evaluations shared between exports ('' = off)")
    p.add_argument("--optimum", nargs="?", const="runs/optimum_cache.json", default=None,
                   metavar="CACHE", help="small systems: the exact optimum, the greedy's and the "
                   "actor's exact costs on the card (core.optimal; solves cached in CACHE, "
                   "default runs/optimum_cache.json, '' = none)")
    train = p.add_argument_group(
        "training first (no --checkpoint: a PPO run of python -m training.train, resumed if "
        "its folder has a checkpoint; --scenario and --system also serve --generalist)")
    train.add_argument("--run-dir", help="the training run folder (default runs/<id>)")
    recipes.add_run_options(train, scenario_required=False, generalist=False, system_help=(
        "system spec JSON to train on (default: core.spec.generate), or to bake for with "
        "--generalist"))
    return p


def main(argv=None) -> Path:
    """Export ``--checkpoint``, bake ``--generalist`` for ``--system``, or train first with
    the training options (``python -m training.train``'s, e.g. ``--scenario 3 --time-budget
    10``) and export that run."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.checkpoint and args.scenario is not None and not args.generalist:
        raise SystemExit(f"{parser.prog}: error: --scenario: the training options train a run "
                         "to export; not with --checkpoint")
    with user_errors(args.system):
        if args.generalist:
            return _bake_main(args, parser)
        return _export_main(args, parser)


def _export_main(args, parser) -> Path:
    checkpoint = args.checkpoint
    if checkpoint is None:
        from training.train import train_run
        if args.scenario is None:
            raise SystemExit(f"{parser.prog}: error: give --checkpoint, or the training "
                             "options (at least --scenario)")
        # an interrupted export picks up where it stopped
        result = train_run(recipes.from_args(args), args.run_dir, resume=True,
                           time_budget=args.time_budget, progress=not args.no_progress)
        checkpoint = str(Path(result["out"]) / "checkpoint.pt")
    folder = export(checkpoint, args.models, slots=args.slots, seed=args.eval_seed,
                    evaluate=not args.no_eval, baseline_cache=args.baseline_cache or None,
                    model_name=args.model_name, replace=args.force, optimum=args.optimum)
    card = json.loads((folder / "card.json").read_text())
    print(f"wrote {folder}/actor.onnx and card.json")
    if "optimum" in card:
        o = card["optimum"]
        print(f"exact: actor {o['actor']:.4f} ({o['actor_ratio']:.4f}x the optimum "
              f"{o['optimal']:.4f}), greedy {o['greedy_ratio']:.4f}x")
    if "evaluation" in card:
        print(card["evaluation"]["verdict"])
    return folder


def _bake_main(args, parser) -> Path:
    if not args.system:
        raise SystemExit(f"{parser.prog}: error: --generalist needs --system FILE (the spec "
                         "to bake for)")
    folder = bake_model(args.generalist, args.system, args.models, scenario=args.scenario,
                        model_name=args.model_name, evaluate=not args.no_eval,
                        slots=args.slots, seed=args.eval_seed,
                        baseline_cache=args.baseline_cache or None, replace=args.force)
    card = json.loads((folder / "card.json").read_text())
    print(f"baked {folder} from {args.generalist} in {card['baked_from']['bake_s']:.2f} s")
    if "evaluation" in card:
        print(card["evaluation"]["verdict"])
    return folder


if __name__ == "__main__":
    main(sys.argv[1:])

"""Export a trained actor to ``models/<id>/actor.onnx`` + ``card.json`` (DESIGN, "The artifacts").

::

    python -m training.export --scenario 3                               # trains (10,5) first
    python -m training.export --scenario 1 --sensors 20 --channels 10 --recipe paper
    python -m training.export --checkpoint runs/s3-n10-m5/checkpoint.pt  # exports a run

The graph takes ``aoi`` float32 [batch, N] and ``csi`` float32 [batch, N, M] (raw power
gains) and returns ``action`` float32 [batch, D], the mean of the virtual action; the
observation normalisation is inside it, the batch axis is dynamic, the weights are embedded
(one self-contained file). Before anything is written, onnxruntime is checked against torch on
random states (max abs difference <= 1e-5) and ``onnx.checker`` (full check) must pass; the
evaluation of the card is run on the ONNX session itself, i.e. on exactly what is shipped.
Both files are written atomically (temp file + os.replace).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from importlib import metadata
from pathlib import Path

import numpy as np
import torch
from torch import nn

from core.files import atomic_write_bytes
from core.policies import virtual_action_policy
from core.spec import SystemSpec
from training.common import (FORMAT_VERSION, atomic_write_json, is_hard, model_id, recipe_of,
                             set_torch_threads)

TOLERANCE = 1e-5
OPSET = 20


class DeployedActor(nn.Module):
    """(aoi [B, N], csi [B, N, M]) -> action [B, D]: the actor's mean, normalisation included."""

    def __init__(self, actor: nn.Module):
        super().__init__()
        self.actor = actor

    def forward(self, aoi: torch.Tensor, csi: torch.Tensor) -> torch.Tensor:
        return self.actor.mean(aoi, csi)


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
    module = DeployedActor(actor).eval()
    example = (torch.ones(3, n_sensors), torch.full((3, n_sensors, n_channels), 1e-4))
    batch = torch.export.Dim("batch", min=1, max=1_000_000)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "actor.onnx"
        torch.onnx.export(module, example, str(path), input_names=["aoi", "csi"],
                          output_names=["action"], opset_version=OPSET, dynamo=True,
                          dynamic_shapes={"aoi": {0: batch}, "csi": {0: batch}},
                          external_data=False, verbose=False)
        extra = [p.name for p in Path(tmp).iterdir() if p.name != "actor.onnx"]
        if extra:
            raise RuntimeError(f"export wrote external files {extra}; expected one file")
        return path.read_bytes()


def check_onnx(data: bytes, actor: nn.Module, spec: SystemSpec, *, batches=(1, 7, 256),
               seed: int = 0) -> float:
    """onnx.checker (full) + names/shapes per DESIGN + onnxruntime vs torch; returns max |diff|."""
    import onnx
    import onnxruntime as ort
    model = onnx.load_from_string(data)
    onnx.checker.check_model(model, full_check=True)
    n, m = spec.n_sensors, spec.n_channels
    ins = {i.name: i for i in model.graph.input}
    outs = [o.name for o in model.graph.output]
    if sorted(ins) != ["aoi", "csi"] or outs != ["action"]:
        raise ValueError(f"ONNX names: inputs {sorted(ins)}, outputs {outs}")
    for name, dims in (("aoi", [n]), ("csi", [n, m])):
        shape = ins[name].type.tensor_type.shape.dim
        if not shape[0].dim_param or [d.dim_value for d in shape[1:]] != dims:
            raise ValueError(f"ONNX input {name}: expected [batch, {dims}], got {shape}")
        if ins[name].type.tensor_type.elem_type != onnx.TensorProto.FLOAT:
            raise ValueError(f"ONNX input {name}: expected float32")
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(seed)
    worst = 0.0
    module = DeployedActor(actor).eval()
    for b in batches:
        aoi, csi = random_states(spec, b, rng)
        got = sess.run(["action"], {"aoi": aoi, "csi": csi})[0]
        with torch.no_grad():
            want = module(torch.from_numpy(aoi), torch.from_numpy(csi)).numpy()
        if got.shape != want.shape or got.dtype != np.float32:
            raise ValueError(f"ONNX output: {got.shape} {got.dtype}, torch {want.shape}")
        worst = max(worst, float(np.abs(got - want).max()))
    if not worst <= TOLERANCE:
        raise ValueError(f"onnxruntime differs from torch by {worst:.3g} > {TOLERANCE:g}")
    return worst


def _version() -> str:
    try:
        return metadata.version("remote-estimation-allocator")
    except metadata.PackageNotFoundError:
        return "0.1.0"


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
    """One honest sentence on how the PPO actor compares with the baselines and the bound.

    Means may be the JSON-safe strings "inf" / "nan" of a diverging actor."""
    res, best = evaluation["results"], evaluation["best_baseline"]
    ppo, b, rr = (float(res[k]["mean"]) for k in ("ppo", best, "round_robin"))
    bound = max(evaluation["lower_bounds"].values())
    rel = (ppo - b) / b
    if rel <= 0:
        head = f"PPO beats the best baseline ({best}, {b:.3f}) by {-100 * rel:.2f}%"
    elif rel <= 0.01:
        head = f"PPO is within 1% of the best baseline ({best}, {b:.3f}): +{100 * rel:.2f}%"
    elif rel <= 0.05:
        head = f"PPO is within 5% of the best baseline ({best}, {b:.3f}): +{100 * rel:.2f}%"
    else:
        head = (f"PPO FALLS SHORT of the best baseline ({best}, {b:.3f}) by {100 * rel:.2f}% "
                "(more than the 5% target)")
    return (f"{head}; average sum MSE {ppo:.3f} vs round robin {rr:.3f} "
            f"({100 * (ppo - rr) / rr:+.1f}%), {100 * (ppo - bound) / bound:.2f}% above the "
            f"lower bound {bound:.3f}.")


def export(checkpoint, models_dir="models", *, slots: int | None = None, seed: int | None = None,
           num_envs: int | None = None, evaluate: bool = True, model_name: str | None = None,
           baseline_cache=None) -> Path:
    """Export the PPO actor of ``checkpoint`` to ``models_dir/<id>/``; returns the folder."""
    from training import evaluate as ev
    from training.ppo import load_actor
    set_torch_threads(1)
    actor, cfg, spec = load_actor(checkpoint)
    recipe = recipe_of(cfg)
    mid = model_name or model_id(cfg.scenario, cfg.n_sensors, cfg.n_channels, cfg.mapping,
                                 recipe, is_hard(spec))
    data = to_onnx_bytes(actor, cfg.n_sensors, cfg.n_channels)
    max_diff = check_onnx(data, actor, spec)
    card = {
        "id": mid, "scenario": cfg.scenario, "mapping": cfg.mapping, "policy": "ppo",
        "recipe": recipe,
        "actor": {"structure": cfg.actor, "expert_start": cfg.expert,
                  "parameters": sum(p.numel() for p in actor.parameters())},
        "n_sensors": cfg.n_sensors, "n_channels": cfg.n_channels,
        "virtual_dim": cfg.action_dim,
        "inputs": {"aoi": ["batch", cfg.n_sensors], "csi": ["batch", cfg.n_sensors, cfg.n_channels]},
        "outputs": {"action": ["batch", cfg.action_dim]},
        "system": spec.model_dump(mode="json"),
        "training": {**_training_summary(cfg, Path(checkpoint).parent),
                     "selected": getattr(actor, "selected", None)},
        "onnx": {"opset": OPSET, "max_abs_diff_vs_torch": max_diff, "tolerance": TOLERANCE,
                 "normalisation": cfg.obs_norm, "torch": torch.__version__},
        "version": _version(), "format": FORMAT_VERSION,
    }
    if evaluate:
        with tempfile.TemporaryDirectory() as tmp:
            onnx_path = Path(tmp) / "actor.onnx"
            onnx_path.write_bytes(data)
            policy = virtual_action_policy(ev.onnx_mean_fn(onnx_path), spec, cfg.scenario, cfg.mapping)
            t0 = time.perf_counter()
            report = ev.evaluate_all(
                spec, cfg.scenario, {"ppo": policy}, mapping=cfg.mapping,
                slots=slots or ev.DEFAULT_SLOTS, seed=ev.DEFAULT_SEED if seed is None else seed,
                num_envs=num_envs or ev.DEFAULT_NUM_ENVS, cache=baseline_cache)
        card["evaluation"] = {
            "slots": report["slots"], "seed": report["seed"], "num_envs": report["num_envs"],
            "results": {k: {"mean": v["mean"], "ci95": v["ci95"]}
                        for k, v in report["results"].items()},
            "lower_bounds": report["lower_bounds"], "best_baseline": report["best_baseline"],
            "comparison": report["comparison"]["ppo"], "verdict": verdict(report),
            "wall_s": round(time.perf_counter() - t0, 1)}
    folder = Path(models_dir) / mid
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(folder / "actor.onnx", data)
    atomic_write_json(folder / "card.json", card)
    return folder


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m training.export", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", help="PPO checkpoint to export (else: train first)")
    p.add_argument("--models", default="models", help="models folder")
    p.add_argument("--id", dest="model_name", help="model id (default: DESIGN's id)")
    p.add_argument("--slots", type=int, default=None, help="evaluation slots (10,000)")
    p.add_argument("--eval-seed", type=int, default=None)
    p.add_argument("--no-eval", action="store_true", help="skip the card's evaluation")
    p.add_argument("--baseline-cache", default="runs/baseline_cache.json",
                   help="JSON cache of baseline evaluations shared between exports ('' = off)")
    p.add_argument("--run-dir", help="training run folder when training (default runs/<id>)")
    return p


def main(argv=None) -> Path:
    """Export ``--checkpoint``, or train first with ``python -m training.train``'s options
    (any option not listed here goes to it, e.g. ``--scenario 3 --time-budget 10``)."""
    args, train_argv = build_parser().parse_known_args(argv)
    checkpoint = args.checkpoint
    if checkpoint is None:
        from training import train as tr
        if not train_argv:
            raise SystemExit("give --checkpoint, or the training options (at least --scenario)")
        targs = tr.build_parser().parse_args(train_argv)
        if args.run_dir:
            targs.out = args.run_dir
        targs.resume = True  # an interrupted export picks up where it stopped
        result = tr.run(targs)
        checkpoint = str(Path(result["out"]) / "checkpoint.pt")
    folder = export(checkpoint, args.models, slots=args.slots, seed=args.eval_seed,
                    evaluate=not args.no_eval, baseline_cache=args.baseline_cache or None,
                    model_name=args.model_name)
    card = json.loads((folder / "card.json").read_text())
    print(f"wrote {folder}/actor.onnx and card.json")
    if "evaluation" in card:
        print(card["evaluation"]["verdict"])
    return folder


if __name__ == "__main__":
    main(sys.argv[1:])

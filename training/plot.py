"""Training curves like the paper's Fig. 5: average sum MSE against episodes, per scenario.

::

    python -m training.plot runs/s1-n10-m5 runs/s2-n10-m5 runs/s3-n10-m5 -o curves.png
    python -m training.plot runs/*-n10-m5 --smooth 20 --log -o curves.png

Each run folder's ``metrics.jsonl`` gives one curve (the rollout average sum MSE of the
stochastic policy, smoothed with a moving average); when the run logged periodic
deterministic evaluations they are drawn as markers in the same colour. The legend is the
run's scenario and mapping from ``config.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from core.cli import user_errors
from training.common import read_jsonl


def _label(run: Path) -> str:
    cfg_path = run / "config.json"
    if not cfg_path.exists():
        return run.name
    cfg = json.loads(cfg_path.read_text())
    algo = cfg.get("algo", "ppo").upper()
    tag = f"Scenario {cfg['scenario']}"
    if cfg.get("mapping") == "naive":
        tag += " (naive mapping)"
    envs = f", {cfg['num_envs']} envs" if cfg.get("num_envs", 8) != 8 and algo == "PPO" else ""
    if algo == "PPO":
        recipe = cfg.get("recipe") or ("ours" if cfg.get("actor") == "pairs" else "paper")
        algo += ", our recipe" if recipe == "ours" else ", paper recipe"
    return f"{tag}, {algo} ({cfg['n_sensors']},{cfg['n_channels']}){envs}"


def moving_average(x: np.ndarray, k: int) -> np.ndarray:
    if k <= 1 or len(x) < k:
        return x
    c = np.cumsum(np.insert(x, 0, 0.0))
    head = c[1:k] / np.arange(1, k)
    return np.concatenate([head, (c[k:] - c[:-k]) / k])


def plot(runs, out, *, smooth: int = 10, log: bool = False, title: str | None = None,
         baselines: dict | None = None) -> Path:
    """Draw the curves of ``runs`` (folders) into the PNG ``out``; returns its path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.5), dpi=120)
    curves, dots = [], []
    for i, run in enumerate(map(Path, runs)):
        rows = read_jsonl(run / "metrics.jsonl")
        updates = [r for r in rows if "avg_sum_mse" in r]  # not the expert-start records
        if not updates:
            continue
        color = f"C{i}"
        ep = np.array([r["episodes"] for r in updates], dtype=float)
        mse = np.array([r["avg_sum_mse"] for r in updates], dtype=float)
        curve = moving_average(mse, smooth)
        curves.append(curve)
        ax.plot(ep, curve, color=color, lw=1.4, label=_label(run))
        det = [(r["episodes"], r["eval_det_mse"]) for r in rows
               if np.isfinite(r.get("eval_det_mse", np.nan))]
        if det:
            dots.append((color, np.array(det, dtype=float)))
    # Early deterministic policies can diverge (1e40 and more): scale the axis to the
    # training curves and draw evaluations beyond it as triangles on the top edge.
    finite = np.concatenate([c[np.isfinite(c)] for c in curves]) if curves else np.ones(1)
    lo, hi = float(finite.min()), float(np.percentile(finite, 99))
    for color, det in dots:
        lo = min(lo, float(det[:, 1].min()))
    lo, hi = (lo / 1.2, hi * 1.2) if log else (lo - 0.05 * (hi - lo), hi + 0.1 * (hi - lo))
    for color, det in dots:
        inside = det[:, 1] <= hi
        ax.plot(det[inside, 0], det[inside, 1], "o", ms=2.5, color=color, alpha=0.7)
        ax.plot(det[~inside, 0], np.full((~inside).sum(), hi), "^", ms=3, color=color,
                alpha=0.7, clip_on=False)
    ax.set_ylim(lo, hi)
    for name, value in (baselines or {}).items():
        ax.axhline(value, ls="--", lw=0.8, color="gray")
        ax.annotate(name, (ax.get_xlim()[0], value), fontsize=7, color="gray", va="bottom")
    ax.set_xlabel("episodes")
    ax.set_ylabel("average sum MSE")
    if log:
        ax.set_yscale("log")
    ax.set_title(title or "Training: average sum MSE per episode (lines), deterministic "
                          "evaluations (dots)", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def main(argv=None) -> Path:
    p = argparse.ArgumentParser(prog="python -m training.plot", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", help="run folders with metrics.jsonl")
    p.add_argument("-o", "--out", default="training_curves.png")
    p.add_argument("--smooth", type=int, default=10, help="moving-average window (updates)")
    p.add_argument("--log", action="store_true", help="log y axis")
    p.add_argument("--title")
    p.add_argument("--baseline", action="append", default=[], metavar="NAME=VALUE",
                   help="horizontal reference line (repeatable)")
    args = p.parse_args(argv)
    with user_errors():
        baselines = {k: float(v) for k, _, v in (b.rpartition("=") for b in args.baseline)}
        out = plot(args.runs, args.out, smooth=args.smooth, log=args.log, title=args.title,
                   baselines=baselines)
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main(sys.argv[1:])

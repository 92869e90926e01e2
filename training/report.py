"""Markdown table of the shipped models from their cards: ``python -m training.report``.

One row per ``models/<id>/card.json``: the actor's average sum MSE (10,000 slots, CRN), every
baseline on the same seeds, the lower bounds, the actor's ratio to the best baseline, and how it
was trained (recipe, mapping, minutes). ``--out results/shipped.md`` also writes it where the
docs' results page includes it from (``tests/test_results_current.py`` checks it is current).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from core.cli import user_errors
from core.files import atomic_write_bytes


def rows(models_dir="models") -> list[dict]:
    out = []
    for card_path in sorted(Path(models_dir).glob("*/card.json")):
        card = json.loads(card_path.read_text())
        ev = card.get("evaluation")
        if ev is None:
            continue
        res = ev["results"]
        training = card.get("training") or {}  # a baked card has baked_from instead
        out.append({
            "id": card["id"], "scale": (card["n_sensors"], card["n_channels"]),
            "scenario": card["scenario"], "mapping": card["mapping"],
            "ppo": res["ppo"]["mean"], "ci": res["ppo"]["ci95"],
            "round_robin": res["round_robin"]["mean"], "greedy": res["greedy"]["mean"],
            "persistent": res["persistent"]["mean"],
            "bound": max(ev["lower_bounds"].values()),
            "bound_name": max(ev["lower_bounds"], key=ev["lower_bounds"].get),
            "vs_best": ev["comparison"]["vs_best_baseline"], "best": ev["best_baseline"],
            "slots": ev["slots"], "num_envs": ev["num_envs"], "seed": ev["seed"],
            "episodes": training.get("episodes"),
            "recipe": card.get("recipe", "paper"),
            "minutes": (training.get("wall_s") or float("nan")) / 60,
            "selected_update": (training.get("selected") or {}).get("update"),
        })
    return out


def _f(x) -> str:
    x = float(x)
    return f"{x:.2f}" if x < 1e6 else f"{x:.3g}"


def markdown(models_dir="models") -> str:
    lines = ["| model | (N,M) | recipe | mapping | actor avg sum MSE [95% CI] | round robin "
             "| greedy | persistent | lower bound | actor / best baseline | training min |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows(models_dir):
        ratio = 1 + r["vs_best"]
        lines.append(
            f"| {r['id']} | ({r['scale'][0]},{r['scale'][1]}) | {r['recipe']} | {r['mapping']} "
            f"| {_f(r['ppo'])} [{_f(r['ci'][0])}, {_f(r['ci'][1])}] | {_f(r['round_robin'])} "
            f"| {_f(r['greedy'])} | {_f(r['persistent'])} | {_f(r['bound'])} ({r['bound_name']}) "
            f"| {ratio:.4f} ({r['best']}) | {r['minutes']:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> str:
    p = argparse.ArgumentParser(prog="python -m training.report", description=__doc__)
    p.add_argument("--models", default="models")
    p.add_argument("--out", help="also write the table to this file (e.g. results/shipped.md)")
    args = p.parse_args(argv)
    with user_errors():
        if not Path(args.models).is_dir():
            raise ValueError(f"--models: {args.models} is not a folder")
        text = markdown(args.models)
        if args.out:
            atomic_write_bytes(args.out, (text + "\n").encode())
    print(text)
    return text


if __name__ == "__main__":
    main(sys.argv[1:])

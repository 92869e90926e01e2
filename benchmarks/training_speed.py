"""Training speed: our PPO (numpy vector env) against Stable-Baselines3's PPO (single env).

For each scale and scenario, both learners train for the same number of env slots with the
paper's network sizes, T = 128, minibatch 128, 3 epochs; we time the run, report env slots/s
and the wall time per 100k slots extrapolated from it, and each run's peak resident memory.
Every measurement runs in its own subprocess (so peak RSS is that learner's alone), with
torch on one thread.

    python benchmarks/training_speed.py                    # (10,5) and (50,25), all scenarios
    python benchmarks/training_speed.py --scales 10x5 --slots 4096
    python benchmarks/training_speed.py --json out.json

Bounded in time: ``--slots`` (default 4096 at (10,5), 2048 at (50,25)) per learner and
measurement, and ``--timeout`` seconds per subprocess.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CASES = [(1, "proposed"), (2, "proposed"), (2, "naive"), (3, "proposed")]
DEFAULT_SLOTS = {(10, 5): 4096, (50, 25): 2048}


def _peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def child_ours(scenario, mapping, n, m, slots) -> dict:
    from core.spec import generate
    from training.ppo import PPOConfig, train
    spec = generate(n, m, seed=0)
    num_envs = 8
    episodes = max(num_envs, slots // 128)  # main() passes a multiple of 8 x 128
    cfg = PPOConfig.build(scenario=scenario, n_sensors=n, n_channels=m, mapping=mapping,
                          episodes=episodes, num_envs=num_envs, eval_every=0,
                          checkpoint_every=10**9)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        train(cfg, spec, tmp, progress=False)
        wall = time.perf_counter() - t0
    rows = episodes * 128
    return {"slots": rows, "wall_s": wall, "peak_mib": _peak_mib(), "num_envs": num_envs}


def child_sb3(scenario, mapping, n, m, slots) -> dict:
    import torch
    from stable_baselines3 import PPO

    from core.env import RemoteEstimationEnv
    from core.spec import generate
    from training.common import hidden_sizes
    torch.set_num_threads(1)
    spec = generate(n, m, seed=0)
    env = RemoteEstimationEnv(spec, scenario, mapping=mapping, episode_length=128)
    hidden = hidden_sizes(n, m)
    rows = max(128, (slots // 128) * 128)
    model = PPO("MlpPolicy", env, n_steps=128, batch_size=128, n_epochs=3, gamma=0.95,
                gae_lambda=0.95, clip_range=0.2, ent_coef=0.01, learning_rate=1e-4,
                max_grad_norm=1.0, policy_kwargs={"net_arch": {"pi": hidden, "vf": hidden}},
                device="cpu", seed=0, verbose=0)
    t0 = time.perf_counter()
    model.learn(total_timesteps=rows)
    wall = time.perf_counter() - t0
    return {"slots": rows, "wall_s": wall, "peak_mib": _peak_mib(), "num_envs": 1}


def run_child(kind, scenario, mapping, n, m, slots, timeout) -> dict:
    cmd = [sys.executable, __file__, "--child", kind, "--scenario", str(scenario),
           "--mapping", mapping, "--n", str(n), "--m", str(m), "--slots", str(slots)]
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout, env=env,
                             cwd=ROOT, check=True)
    except subprocess.TimeoutExpired:
        return {"error": f"timeout after {timeout}s"}
    except subprocess.CalledProcessError as exc:
        return {"error": exc.stderr.strip().splitlines()[-1] if exc.stderr else "failed"}
    return json.loads(out.stdout.strip().splitlines()[-1])


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scales", default="10x5,50x25")
    p.add_argument("--slots", type=int, default=None, help="slots per measurement")
    p.add_argument("--timeout", type=float, default=300.0)
    p.add_argument("--json", help="write the rows here")
    p.add_argument("--no-sb3", action="store_true")
    p.add_argument("--child", choices=("ours", "sb3"), help=argparse.SUPPRESS)
    p.add_argument("--scenario", type=int, help=argparse.SUPPRESS)
    p.add_argument("--mapping", default="proposed", help=argparse.SUPPRESS)
    p.add_argument("--n", type=int, help=argparse.SUPPRESS)
    p.add_argument("--m", type=int, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        fn = child_ours if args.child == "ours" else child_sb3
        print(json.dumps(fn(args.scenario, args.mapping, args.n, args.m, args.slots)))
        return []
    rows = []
    header = (f"{'scale':>8} {'scenario':>10} | {'ours slots/s':>12} {'s/100k':>8} {'MiB':>6} | "
              f"{'SB3 slots/s':>11} {'s/100k':>8} {'MiB':>6} | {'speedup':>7}")
    print(header)
    print("-" * len(header))
    for scale in args.scales.split(","):
        n, m = (int(x) for x in scale.lower().split("x"))
        slots = args.slots or DEFAULT_SLOTS.get((n, m), 2048)
        slots = max(1, slots // (128 * 8)) * 128 * 8  # whole updates of 8 envs x T=128
        for scenario, mapping in CASES:
            ours = run_child("ours", scenario, mapping, n, m, slots, args.timeout)
            sb3 = ({"error": "skipped"} if args.no_sb3
                   else run_child("sb3", scenario, mapping, n, m, slots, args.timeout))
            row = {"n_sensors": n, "n_channels": m, "scenario": scenario, "mapping": mapping,
                   "ours": ours, "sb3": sb3}
            for r in (ours, sb3):
                if "wall_s" in r:
                    r["slots_per_s"] = r["slots"] / r["wall_s"]
                    r["s_per_100k"] = 1e5 / r["slots_per_s"]
            if "slots_per_s" in ours and "slots_per_s" in sb3:
                row["speedup"] = ours["slots_per_s"] / sb3["slots_per_s"]
            rows.append(row)
            tag = f"{scenario}{'naive' if mapping == 'naive' else ''}"

            def cell(r):
                if "error" in r:
                    return f"{r['error'][:28]:>28}"
                return f"{r['slots_per_s']:>12.0f} {r['s_per_100k']:>8.1f} {r['peak_mib']:>6.0f}"
            sp = f"{row['speedup']:>6.1f}x" if "speedup" in row else f"{'-':>7}"
            print(f"{scale:>8} {tag:>10} | {cell(ours)} | {cell(sb3)[1:]} | {sp}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2) + "\n")
    return rows


if __name__ == "__main__":
    main()

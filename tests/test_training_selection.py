"""Model selection (the runner's selection callback): the same selected update as before it
moved out of PPO.update/finish (values recorded on the code before the move), and DQN gets it."""

import json

import pytest

torch = pytest.importorskip("torch")

from core.spec import generate  # noqa: E402
from training import dqn, ppo  # noqa: E402
from training.common import load_checkpoint  # noqa: E402

pytestmark = pytest.mark.slow  # trains

# Recorded with the selection inside PPO.update/finish: (update, eval_det_mse, eval_best_mse,
# eval_best_update) of every periodic evaluation, and the selected update of the checkpoint.
RECORDED = {
    "plain": {"evals": [(2, 13.330259670028436, 13.330259670028436, 2),
                        (4, 16.17201630336782, 13.330259670028436, 2),
                        (6, 14.160980009871588, 13.330259670028436, 2)],
              "best_update": 2, "wsum": -42.73857491688614},
    "expert": {"evals": [(0, 10.394839211516452, 10.394839211516452, 0),
                         (2, 10.394839211516452, 10.394839211516452, 0),
                         (4, 10.394839211516452, 10.394839211516452, 0),
                         (6, 10.394839211516452, 10.394839211516452, 0)],
               "best_update": 0, "wsum": -16.78863630883643},
}


def _cfg(name):
    common = dict(scenario=2, n_sensors=3, n_channels=2, seed=0, episodes=12, num_envs=2,
                  episode_length=16, eval_every=2, eval_envs=1)
    if name == "plain":
        return ppo.PPOConfig.build(**common, checkpoint_every=2, eval_slots=10)
    return ppo.PPOConfig.build(**common, mapping="pack", actor="pairs", expert="greedy",
                               pair_hidden=8, bc_rounds=1, bc_envs=2, bc_steps=4,
                               bc_grad_steps=2, critic_warmup=1, eval_slots=20,
                               confirm_slots=50)


@pytest.mark.parametrize("name", ["plain", "expert"])
def test_ppo_selects_the_recorded_update(name, tmp_path):
    ppo.train(_cfg(name), generate(3, 2, seed=1), tmp_path, progress=False)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    evals = [(r["update"], r["eval_det_mse"], r["eval_best_mse"], r["eval_best_update"])
             for r in rows if "eval_det_mse" in r]
    want = RECORDED[name]
    assert [e[0::3] for e in evals] == [e[0::3] for e in want["evals"]]
    assert [x for e in evals for x in e[1:3]] == pytest.approx(
        [x for e in want["evals"] for x in e[1:3]], rel=1e-9)
    best = load_checkpoint(tmp_path / "checkpoint.pt")["best"]
    assert best["update"] == want["best_update"]
    wsum = float(sum(v.double().sum() for v in best["actor"].values()))
    assert wsum == pytest.approx(want["wsum"], rel=1e-9)


def test_dqn_gets_the_same_selection(tmp_path):
    cfg = dqn.DQNConfig.build(n_sensors=3, n_channels=2, seed=0, episodes=8, num_envs=2,
                              episode_length=16, learning_starts=8, minibatch_size=16, buffer_per_nm=5,
                              eval_every=1, eval_slots=10, eval_envs=1)
    dqn.train(cfg, generate(3, 2, seed=1), tmp_path, progress=False)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    dets = [r["eval_det_mse"] for r in rows]
    assert len(dets) == 4 and rows[-1]["eval_best_mse"] == min(dets)
    ckpt = load_checkpoint(tmp_path / "checkpoint.pt")
    assert ckpt["best"]["update"] == rows[-1]["eval_best_update"] == 1 + dets.index(min(dets))
    policy, spec = dqn.load_dqn_policy(tmp_path / "checkpoint.pt")  # the selected Q network
    from core.evaluate import evaluate_policy
    from training.runner import EVAL_SEED
    mse = evaluate_policy(spec, 1, policy, slots=10, seed=EVAL_SEED, num_envs=1).mean
    assert mse == pytest.approx(min(dets))

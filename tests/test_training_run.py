"""Tiny end-to-end runs of the real entry points: train, evaluate, export, for every scenario,
both Scenario-2 mappings and the DQN benchmark (CleanRL's smoke-test habit)."""

import json
import math

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from core.spec import generate  # noqa: E402
from training import evaluate as ev  # noqa: E402
from training import train as tr  # noqa: E402
from training.export import export  # noqa: E402

pytestmark = pytest.mark.slow  # trains, runs Ray or starts servers

TINY = ["--episodes", "4", "--num-envs", "2", "--set", "episode_length=16",
        "--set", "eval_every=1", "--set", "eval_slots=20", "--set", "eval_envs=1",
        "--no-progress"]
# the project's recipe with cloning shrunk to a few states and steps
OURS = ["--set", "bc_rounds=2", "--set", "bc_envs=2", "--set", "bc_steps=8",
        "--set", "bc_grad_steps=5", "--set", "critic_warmup=1", "--set", "pair_hidden=8"]
CASES = [(1, "proposed", "paper"), (2, "proposed", "paper"), (2, "naive", "paper"),
         (3, "proposed", "paper"), (1, "assign", "ours"), (2, "pack", "ours"), (3, "pack", "ours"),
         (3, "choice", "ours")]


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    path = tmp_path_factory.mktemp("sys") / "system.json"
    generate(3, 2, seed=0).save(path)
    return str(path)


def _records(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.parametrize("scenario,mapping,recipe", CASES)
def test_train_evaluate_export(system, tmp_path, scenario, mapping, recipe):
    run = tmp_path / "run"
    tr.main(["--scenario", str(scenario), "--sensors", "3", "--channels", "2", "--recipe", recipe,
             "--mapping", mapping, "--system", system, "--out", str(run), *TINY,
             *(OURS if recipe == "ours" else [])])
    for name in ("config.json", "system.json", "metrics.jsonl", "checkpoint.pt"):
        assert (run / name).exists(), name
    recs = _records(run)
    if recipe == "ours":  # cloning rounds, then the start's evaluation as update 0
        assert [r["bc_round"] for r in recs[:2]] == [1, 2]
        assert recs[2]["update"] == 0 and recs[2]["eval_best_update"] == 0
        assert recs[3]["critic_only"] and not recs[4]["critic_only"]
        recs = recs[3:]
    assert [r["update"] for r in recs] == [1, 2]
    for key in ("avg_sum_mse", "approx_kl", "clipfrac", "explained_variance", "eval_det_mse"):
        assert key in recs[-1]
    assert recs[-1]["slots"] == 2 * 2 * 16

    report = ev.main(["--checkpoint", str(run / "checkpoint.pt"), "--slots", "30",
                      "--num-envs", "1", "--out", str(tmp_path / "eval.json")])
    assert set(report["results"]) == {"ppo", "round_robin", "greedy", "persistent"}
    assert "floor" in report["lower_bounds"]
    assert json.loads((tmp_path / "eval.json").read_text())["slots"] == 30

    folder = export(run / "checkpoint.pt", tmp_path / "models", slots=30, num_envs=1)
    expected_id = {"paper": "paper-", "ours": ""}[recipe] * (mapping != "naive") + \
        f"s{scenario}{'naive' if mapping == 'naive' else ''}-n3-m2"
    assert folder.name == expected_id
    assert sorted(p.name for p in folder.iterdir()) == ["actor.onnx", "card.json"]
    card = json.loads((folder / "card.json").read_text())
    assert card["id"] == expected_id and card["scenario"] == scenario
    assert card["mapping"] == mapping and card["policy"] == "ppo" and card["recipe"] == recipe
    assert card["actor"]["structure"] == ("pairs" if recipe == "ours" else "mlp")
    assert (card["n_sensors"], card["n_channels"]) == (3, 2)
    assert card["system"] == json.loads(open(system).read())
    assert set(card["evaluation"]["results"]) == {"ppo", "round_robin", "greedy", "persistent"}
    for r in card["evaluation"]["results"].values():
        assert set(r) == {"mean", "ci95"}
    assert card["evaluation"]["slots"] == 30 and "verdict" in card["evaluation"]
    assert "lower_bounds" in card["evaluation"] and "training" in card and "version" in card


def test_dqn_train_and_evaluate(system, tmp_path):
    run, ppo_run = tmp_path / "dqn", tmp_path / "ppo"
    tr.main(["--scenario", "1", "--algo", "dqn", "--sensors", "3", "--channels", "2",
             "--system", system, "--out", str(run), "--episodes", "4", "--num-envs", "2",
             "--set", "episode_length=16", "--set", "learning_starts=8", "--set", "minibatch_size=16",
             "--no-progress"])
    recs = _records(run)
    assert len(recs) == 2 and recs[-1]["loss"] is not None
    assert recs[-1]["epsilon"] == pytest.approx(0.999 ** 32)
    tr.main(["--scenario", "1", "--sensors", "3", "--channels", "2", "--system", system,
             "--recipe", "paper", "--out", str(ppo_run), *TINY])
    report = ev.main(["--checkpoint", str(ppo_run / "checkpoint.pt"),
                      "--dqn", str(run / "checkpoint.pt"), "--slots", "20", "--num-envs", "1"])
    assert {"ppo", "dqn", "greedy"} <= set(report["results"])
    assert "rate_relaxation" in report["lower_bounds"]


def test_dqn_action_table_at_paper_scale():
    from training.dqn import DQNConfig, action_table
    table = action_table(6, 3)
    assert table.shape == (120, 6) and DQNConfig.build(n_sensors=6, n_channels=3).finalize().n_actions == 120
    assert len({tuple(r) for r in table}) == 120
    for row in table:  # exactly M sensors, distinct channels 0..M-1
        assert sorted(row[row >= 0].tolist()) == [0, 1, 2]


def test_cli_rejects_dqn_outside_scenario_1(system, tmp_path):
    with pytest.raises(SystemExit):
        tr.main(["--scenario", "3", "--algo", "dqn", "--sensors", "3", "--channels", "2",
                 "--system", system, "--out", str(tmp_path / "x"), "--no-progress"])


def test_paper_sizes():
    from training.common import hidden_sizes, model_id, paper_episodes
    # K = sqrt(2) log2(6) = 3.655 at (10, 5)
    assert hidden_sizes(10, 5) == [256, 183, 110]
    assert paper_episodes(10, 5) == 3536 and paper_episodes(6, 3) == 2122
    assert model_id(3, 10, 5) == "s3-n10-m5" and model_id(2, 10, 5, "naive") == "s2naive-n10-m5"
    assert model_id(1, 10, 5, recipe="paper") == "paper-s1-n10-m5"
    assert model_id(2, 10, 5, "pack", hard=True) == "hard-s2-n10-m5"
    np.testing.assert_equal(hidden_sizes(20, 10), [343, 245, 147])


def test_baseline_cache_is_reused(tmp_path):
    spec = generate(3, 2, seed=0)
    cache = tmp_path / "cache.json"
    a = ev.evaluate_all(spec, 2, {}, slots=20, num_envs=1, cache=cache)
    b = ev.evaluate_all(spec, 2, {}, slots=20, num_envs=1, cache=cache)
    assert all(b["results"][k].get("cached") for k in ("greedy", "round_robin", "persistent"))
    for k in a["results"]:
        assert a["results"][k]["mean"] == b["results"][k]["mean"]
    c = ev.evaluate_all(spec, 2, {}, slots=20, num_envs=1, seed=1, cache=cache)
    assert not c["results"]["greedy"].get("cached")  # another seed is another key


def test_plot_writes_png_from_jsonl_logs(tmp_path):
    from training import plot
    for s in (1, 3):
        run = tmp_path / f"s{s}"
        run.mkdir()
        (run / "config.json").write_text(json.dumps(
            {"algo": "ppo", "scenario": s, "mapping": "proposed", "n_sensors": 3, "n_channels": 2}))
        rows = [{"update": u, "episodes": 8 * u, "avg_sum_mse": 100.0 / u + s,
                 **({"eval_det_mse": 1e40 if u == 2 else 50.0 / u} if u % 2 == 0 else {})}
                for u in range(1, 30)]
        (run / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    out = plot.main([str(tmp_path / "s1"), str(tmp_path / "s3"), "-o", str(tmp_path / "c.png"),
                     "--baseline", "greedy=40"])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_export_cli_trains_when_no_checkpoint_is_given(system, tmp_path):
    from training import export as ex
    folder = ex.main(["--scenario", "3", "--sensors", "3", "--channels", "2", "--system", system,
                      "--recipe", "paper", "--id", "s3-n3-m2",
                      "--episodes", "2", "--set", "episode_length=16", "--set", "num_envs=2",
                      "--set", "eval_every=0", "--run-dir", str(tmp_path / "run"),
                      "--models", str(tmp_path / "models"), "--slots", "20",
                      "--baseline-cache", "", "--no-progress"])
    assert (tmp_path / "run" / "checkpoint.pt").exists()
    assert folder == tmp_path / "models" / "s3-n3-m2"
    card = json.loads((folder / "card.json").read_text())
    assert card["training"]["selected"]["which"] == "last"  # eval_every=0: no model selection
    assert card["evaluation"]["slots"] == 20


def test_time_budget_stops_cleanly_and_keeps_the_start(system, tmp_path):
    """A budget spent by the expert start: PPO stops after one update, the checkpoint holds
    the start as the best actor, and --resume continues from there."""
    run = tmp_path / "run"
    out = tr.main(["--scenario", "2", "--system", system, "--out", str(run), "--episodes", "40",
                   "--time-budget", "0.0001", *TINY[2:], *OURS])
    assert out["update"] == 1
    ckpt = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ckpt["best"]["update"] == 0 and not ckpt["done"]
    out = tr.main(["--scenario", "2", "--system", system, "--out", str(run), "--episodes", "40",
                   "--resume", "--stop-after", "2", *TINY[2:], *OURS])
    assert out["update"] == 2


def test_bad_system_is_one_line_naming_the_field(tmp_path):
    bad = tmp_path / "bad.json"
    spec = json.loads(generate(3, 2, seed=0).to_json())
    spec["radio"]["blocklength"] = -5
    bad.write_text(json.dumps(spec))
    with pytest.raises(SystemExit, match="blocklength"):
        tr.main(["--scenario", "1", "--system", str(bad), "--no-progress"])


def test_export_with_only_a_scenario_trains_the_default_system(tmp_path):
    """`python -m training.export --scenario 3`, as DESIGN types it: (10,5), our recipe."""
    from training import export as ex
    folder = ex.main(["--scenario", "3", "--episodes", "2", "--set", "episode_length=8",
                      "--set", "num_envs=2", "--set", "eval_every=0", *OURS,
                      "--run-dir", str(tmp_path / "run"), "--models", str(tmp_path / "models"),
                      "--no-eval", "--no-progress"])
    assert folder == tmp_path / "models" / "s3-n10-m5"
    card = json.loads((folder / "card.json").read_text())
    assert (card["n_sensors"], card["n_channels"], card["mapping"]) == (10, 5, "pack")


def test_exploding_costs_keep_losses_finite_and_warn(tmp_path):
    """PPO from scratch on a system whose costs blow up: rewards are clipped, the losses stay
    finite, and every clipped update is reported loudly."""
    spec = json.loads(generate(3, 2, seed=0).to_json())
    for plant in spec["plants"]:
        plant["A"] = [[40.0, 0.0], [0.0, 40.0]]  # J(tau) ~ 40^(2 tau): inf within 100 slots
    path = tmp_path / "wild.json"
    path.write_text(json.dumps(spec))
    with pytest.warns(RuntimeWarning, match="rewards clipped"):
        tr.main(["--scenario", "1", "--recipe", "paper", "--system", str(path),
                 "--out", str(tmp_path / "run"), "--episodes", "4", "--num-envs", "2",
                 "--set", "episode_length=64", "--set", "eval_every=0", "--no-progress"])
    recs = _records(tmp_path / "run")
    assert all(np.isfinite(r["pg_loss"]) and np.isfinite(r["v_loss"]) for r in recs)
    assert sum(r["clipped_rewards"] for r in recs) > 0


def test_warm_start_from_a_smaller_system(system, tmp_path):
    """init_from carries a pair actor's weights to another (N, M); a flat actor is refused."""
    small = tmp_path / "small"
    tr.main(["--scenario", "1", "--system", system, "--out", str(small), *TINY, *OURS])
    big = tmp_path / "big"
    tr.main(["--scenario", "1", "--sensors", "6", "--channels", "3", "--out", str(big), *TINY,
             *OURS, "--set", f"init_from={small / 'checkpoint.pt'}", "--set", "bc_rounds=1"])
    before = torch.load(small / "checkpoint.pt", weights_only=False)["best"]["actor"]
    after = torch.load(big / "checkpoint.pt", weights_only=False)["actor"]
    drift = (after["net.pair_embed.weight"] - before["net.pair_embed.weight"]).abs().max()
    assert drift < 0.05  # a few cloning and PPO steps away from the source, not a fresh init
    paper = tmp_path / "paper"
    tr.main(["--scenario", "1", "--system", system, "--recipe", "paper", "--out", str(paper),
             *TINY])
    with pytest.raises(SystemExit, match="init_from"):
        tr.main(["--scenario", "1", "--system", system, "--out", str(tmp_path / "x"), *TINY,
                 *OURS, "--set", f"init_from={paper / 'checkpoint.pt'}"])


def test_final_check_keeps_the_start_over_a_noisy_selection(system, tmp_path):
    """A selected actor that is worse than the expert start on the confirmation seed is
    dropped: the run ships its start (model selection never ships worse than the start)."""
    from training.ppo import PPO, PPOConfig
    from training.runner import Run
    cfg = PPOConfig.build(scenario=2, n_sensors=3, n_channels=2, mapping="pack", actor="pairs",
                          expert="greedy", pair_hidden=8, bc_rounds=1, bc_envs=2, bc_steps=4,
                          bc_grad_steps=2, eval_slots=20, eval_envs=1, confirm_slots=200)
    run = Run(tmp_path / "run", "ppo", cfg, generate(3, 2, seed=0), resume=False)
    algo = PPO(run.cfg, run.spec, run)
    selection = run.selection
    worse = {k: v.clone() for k, v in selection.start.items()}
    worse["sensor_head.bias"][0] = -50.0  # every priority clamps to -1: a different plan
    worse["pair_head.bias"][0] = -50.0  # and no channel is allowed: nothing is sent
    start_mse = selection.start_mse
    assert start_mse == selection.best["mse"] > 0  # mark_start's evaluation of the start
    selection.best = {"mse": 0.0, "update": 7, "actor": worse}
    record = selection.finish(algo)
    assert record["kept"] == "start" and selection.best["update"] == 0
    assert selection.best["mse"] == start_mse  # the kept actor's evaluation, not the dropped one's
    assert record["confirm_best_mse"] > record["confirm_start_mse"]
    assert selection.finish(algo) is None  # nothing left to check



@pytest.mark.parametrize("cap,finite", [(20.0, True), (math.inf, False)])
def test_capped_logratio_keeps_the_gradient_finite(cap, finite):
    """One sample whose log pi_new / pi_old is 800 (exp overflows) and whose advantage is
    negative: uncapped the loss is inf and its gradient NaN (what poisoned the paper recipe's
    actor at (51,17) in Scenario 3); capped, both are finite and the other samples still count."""
    from training.ppo import clipped_surrogate
    logratio = torch.tensor([800.0, 0.1, -0.1], requires_grad=True)
    loss, ratio, _ = clipped_surrogate(logratio, torch.tensor([-1.0, 1.0, 1.0]), 0.2, cap)
    loss.backward()
    assert bool(torch.isfinite(logratio.grad).all()) == finite
    if finite:
        assert torch.isfinite(loss) and logratio.grad[1] < 0  # raise the good action's prob

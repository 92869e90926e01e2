"""Save/load round trips, resume after a kill, and determinism with a seed (SB3's habits)."""

import json

import pytest

torch = pytest.importorskip("torch")

from core.spec import generate  # noqa: E402
from training import dqn, ppo  # noqa: E402
from training.common import load_checkpoint  # noqa: E402

pytestmark = pytest.mark.slow  # trains, runs Ray or starts servers

TIMING = {"env_s", "update_s"}


@pytest.fixture(scope="module")
def spec():
    return generate(3, 2, seed=1)


def ppo_cfg(seed=0, scenario=2):
    return ppo.PPOConfig.build(scenario=scenario, n_sensors=3, n_channels=2, seed=seed, episodes=8,
                               num_envs=2, episode_length=16, checkpoint_every=1, eval_every=2,
                               eval_slots=10, eval_envs=1)


def dqn_cfg(seed=0):
    return dqn.DQNConfig.build(n_sensors=3, n_channels=2, seed=seed, episodes=8, num_envs=2,
                               episode_length=16, learning_starts=8, minibatch_size=16,
                               checkpoint_every=1, buffer_per_nm=5)


def _same_state(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for k in a:
        x, y = a[k], b[k]
        if isinstance(x, torch.Tensor):
            if not torch.equal(x, y):
                return False
        elif isinstance(x, dict):
            if not _same_state(x, y):
                return False
        elif isinstance(x, list):
            if len(x) != len(y) or not all(_same_state(p, q) if isinstance(p, dict) else p == q
                                           for p, q in zip(x, y)):
                return False
        elif hasattr(x, "shape"):  # numpy
            if not (x == y).all():
                return False
        elif x != y:
            return False
    return True


def _log(run):
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


@pytest.mark.parametrize("algo", ["ppo", "dqn"])
def test_resume_after_kill_is_identical_to_a_straight_run(spec, tmp_path, algo):
    mod, cfg = (ppo, ppo_cfg) if algo == "ppo" else (dqn, dqn_cfg)
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    mod.train(cfg(), spec, straight, progress=False)
    mod.train(cfg(), spec, killed, stop_after=2, progress=False)
    assert not load_checkpoint(killed / "checkpoint.pt")["done"]
    # The process died after writing one more log line than the checkpoint knows about.
    with open(killed / "metrics.jsonl", "a") as f:
        f.write('{"update": 3, "torn": true}\n')
    mod.train(cfg(), None, killed, resume=True, progress=False)
    a, b = load_checkpoint(straight / "checkpoint.pt"), load_checkpoint(killed / "checkpoint.pt")
    assert a["done"] and b["done"] and a["update"] == b["update"] == 4
    keys = ["actor", "critic", "actor_opt", "critic_opt"] if algo == "ppo" else ["q", "target", "opt"]
    for key in keys:
        assert _same_state(a[key], b[key]), key
    assert _log(straight) == _log(killed)


def test_same_seed_same_run_different_seed_different_run(spec, tmp_path):
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        ppo.train(ppo_cfg(seed, scenario=3), spec, tmp_path / name, progress=False)
    a, b, c = (load_checkpoint(tmp_path / n / "checkpoint.pt") for n in "abc")
    assert _same_state(a["actor"], b["actor"]) and _same_state(a["critic"], b["critic"])
    assert _log(tmp_path / "a") == _log(tmp_path / "b")
    assert not _same_state(a["actor"], c["actor"])


def test_save_load_round_trip(spec, tmp_path):
    ppo.train(ppo_cfg(), spec, tmp_path / "r", progress=False)
    ckpt = load_checkpoint(tmp_path / "r" / "checkpoint.pt")
    last, cfg, spec2 = ppo.load_actor(tmp_path / "r" / "checkpoint.pt", which="last")
    assert _same_state(last.state_dict(), ckpt["actor"])
    assert spec2 == spec and cfg.to_dict() == ckpt["config"]
    best, _, _ = ppo.load_actor(tmp_path / "r" / "checkpoint.pt")
    assert _same_state(best.state_dict(), ckpt["best"]["actor"])
    assert best.selected["update"] == ckpt["best"]["update"]
    aoi, csi = torch.ones(4, 3), torch.full((4, 3, 2), 1e-3)
    mean, std = last(aoi, csi)
    assert mean.shape == (4, cfg.action_dim) and (mean.abs() <= 1).all() and (std > 0).all()


def test_resume_of_a_finished_run_is_a_no_op(spec, tmp_path):
    ppo.train(ppo_cfg(), spec, tmp_path / "r", progress=False)
    before = load_checkpoint(tmp_path / "r" / "checkpoint.pt")
    ppo.train(ppo_cfg(), None, tmp_path / "r", resume=True, progress=False)
    after = load_checkpoint(tmp_path / "r" / "checkpoint.pt")
    assert _same_state(before["actor"], after["actor"])
    assert len(_log(tmp_path / "r")) == 4

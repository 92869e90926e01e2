"""The generalist: training across drawn systems, export, baking (CLI and service) round trips."""

import json
import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from core.bake import bake, baked_id  # noqa: E402
from core.features import TAU_CAP, feature_constants  # noqa: E402
from core.spec import generate  # noqa: E402
from service.app import create_app  # noqa: E402
from service.settings import Settings  # noqa: E402
from training import export as ex  # noqa: E402
from training import train as tr  # noqa: E402
from training.actors import PairActor  # noqa: E402
from training.common import is_hard  # noqa: E402
from training.generalist import TRANSITION_MAX_CHANNELS, draw_system  # noqa: E402
from training.ppo import PPOConfig, load_actor  # noqa: E402

pytestmark = pytest.mark.slow  # trains, runs Ray or starts servers

with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message=".*httpx2.*")
    from fastapi.testclient import TestClient  # noqa: E402

TINY = ["--episodes", "4", "--num-envs", "2", "--sensors", "3:5", "--channels", "2:3",
        "--set", "episode_length=8", "--set", "eval_every=1", "--set", "eval_slots=20",
        "--set", "eval_envs=1", "--set", "bc_systems=2", "--set", "bc_envs=2",
        "--set", "bc_steps=8", "--set", "bc_grad_steps=5", "--set", "critic_warmup=1",
        "--set", "val_systems=2", "--set", "pair_hidden=8", "--set", "confirm_slots=20",
        "--no-progress"]


def _shaken(actor: torch.nn.Module, seed: int = 0) -> torch.nn.Module:
    """The actor with its heads' weights scaled up, so that its outputs vary with the state."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=gen))
    return actor.eval()


@pytest.mark.parametrize("scenario,mapping,next_slot", [(1, "assign", False), (3, "pack", False),
                                                       (2, "pack", True), (2, "choice", True)])
def test_bake_matches_torch_on_the_baked_system(scenario, mapping, next_slot):
    """Also with next-slot features, whose constants have a level axis (H symbolic: 8 on
    both families here, 5 in the export's example, 3 for the three-level system)."""
    actor = _shaken(PairActor(generate(4, 2, seed=0), scenario, mapping, hidden=16,
                              next_slot=next_slot))
    graph = ex.generalist_onnx_bytes(actor)
    for spec in (generate(7, 3, seed=1001), generate(5, 2, seed=1002, gain_levels="transition"),
                 generate(3, 1, seed=1003, gain_levels=[1e-8, 1e-6, 1e-4])):
        baked = bake(graph, spec, scenario, mapping)
        actor.load_system(spec)
        assert ex.check_onnx(baked, actor, spec) <= ex.TOLERANCE
        with torch.no_grad():  # and the system matters: another system's constants differ
            aoi, csi = ex.random_states(spec, 64, np.random.default_rng(0))
            own = actor.mean(torch.from_numpy(aoi), torch.from_numpy(csi))
            actor.load_system(generate(spec.n_sensors, spec.n_channels, seed=7))
            other = actor.mean(torch.from_numpy(aoi), torch.from_numpy(csi))
        assert not torch.allclose(own, other)


def test_bake_rejects_a_per_system_graph():
    spec = generate(3, 2, seed=0)
    graph = ex.to_onnx_bytes(PairActor(spec, 1, "assign", hidden=8), 3, 2)
    with pytest.raises(ValueError, match="generalist: graph inputs"):
        bake(graph, spec, 1, "assign")


def test_feature_constants_shapes_and_values():
    spec = generate(4, 2, seed=3)
    c = feature_constants(spec)
    assert c["log_urgency"].shape == (4, TAU_CAP + 1) and c["log_urgency"].dtype == np.float32
    from core.plant import CostTable
    table = CostTable(spec.plant_matrices()).table
    np.testing.assert_allclose(c["log_urgency"][:, 5], np.log(table[:, 6] - table[:, 1]),
                               rtol=1e-5)
    np.testing.assert_array_equal(c["log_urgency"][:, 0], c["log_urgency"][:, 1])  # 0 reads as 1
    np.testing.assert_allclose(c["gain_norm"], [-4.5, 3.5])  # paper levels 1e-8 .. 1e-1
    np.testing.assert_allclose(c["radio"], [spec.radio.p_max_w / spec.radio.noise_w, 200, 2],
                               rtol=1e-6)
    assert c["log_cost"].shape == (4, TAU_CAP + 1) and c["log_cost"].dtype == np.float32
    np.testing.assert_allclose(c["log_cost"][:, 7], np.log(table[:, 7] / table[:, 1]), rtol=1e-5)
    np.testing.assert_array_equal(c["log_cost"][:, :2], 0.0)  # tau = 0 reads as 1


def test_draws_are_deterministic_and_in_range():
    cfg = PPOConfig.build(scenario=2, actor="pairs", mapping="pack", generalist=True,
                          sensors_range=(6, 30), channels_range=(2, 25), scr_range=(1.5, 3.0)).finalize()
    specs = [draw_system(cfg, k) for k in range(12)]
    again = draw_system(cfg, 5)
    assert again.to_json() == specs[5].to_json()
    for spec in specs:
        n, m = spec.n_sensors, spec.n_channels
        assert 6 <= n <= 30 and 2 <= m <= 25
        top = TRANSITION_MAX_CHANNELS if is_hard(spec) else 25
        assert min(max(2, round(n / 3.0)), top) <= m <= min(top, max(2, round(n / 1.5)))
    assert {is_hard(s) for s in specs} == {True, False}  # both families are drawn


def test_log_scale_draws_as_many_systems_per_doubling_of_n():
    cfg = PPOConfig.build(scenario=2, actor="pairs", mapping="pack", generalist=True,
                          sensors_range=(2, 15), channels_range=(1, 8), sensors_scale="log",
                          families=("paper",)).finalize()
    n = np.array([draw_system(cfg, k).n_sensors for k in range(600)])
    assert n.min() == 2 and n.max() <= 15
    counts = [np.sum((n >= lo) & (n < 2 * lo)) for lo in (2, 4, 8)]  # 2-3, 4-7, 8-15
    assert all(abs(c - 200) < 45 for c in counts), counts  # uniform N: 86, 171, 343
    with pytest.raises(ValueError, match="sensors_scale"):
        PPOConfig.build(scenario=2, actor="pairs", mapping="pack", generalist=True,
                        sensors_scale="square").finalize()


def test_generalist_config_refuses_a_size_bound_actor():
    with pytest.raises(ValueError, match="generalist: needs actor 'pairs'"):
        PPOConfig.build(scenario=2, actor="mlp", mapping="proposed", generalist=True).finalize()


@pytest.fixture(scope="module")
def generalist_run(tmp_path_factory):
    run = tmp_path_factory.mktemp("gen") / "run"
    tr.main(["--scenario", "3", "--generalist", "--out", str(run), *TINY])
    return run


def test_generalist_trains_on_a_new_system_every_update(generalist_run):
    recs = [json.loads(x) for x in (generalist_run / "metrics.jsonl").read_text().splitlines()]
    rounds = [r for r in recs if "bc_round" in r]
    assert len(rounds) == 1 and rounds[0]["bc_states"] == 2 * 2 * 8  # 2 systems pooled, one round
    updates = [r for r in recs if r.get("update", 0) > 0]
    assert [r["update"] for r in updates] == [1, 2]
    assert all(3 <= r["n_sensors"] <= 5 and 2 <= r["n_channels"] <= 3 for r in updates)
    assert all(r["eval_det_mse"] > 0.5 for r in updates)  # a ratio to the greedy


def test_generalist_resumes_bit_for_bit(generalist_run, tmp_path):
    run = tmp_path / "run"
    tr.main(["--scenario", "3", "--generalist", "--out", str(run), *TINY, "--stop-after", "1"])
    tr.main(["--scenario", "3", "--generalist", "--out", str(run), *TINY, "--resume"])
    a = torch.load(run / "checkpoint.pt", weights_only=False)["actor"]
    b = torch.load(generalist_run / "checkpoint.pt", weights_only=False)["actor"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.fixture(scope="module")
def shipped(generalist_run, tmp_path_factory):
    """A models folder with the exported generalist (as models/generalist-s3 ships)."""
    models = tmp_path_factory.mktemp("models")
    folder = ex.main(["--checkpoint", str(generalist_run / "checkpoint.pt"), "--models",
                      str(models)])
    return models, folder


def test_export_writes_a_generalist_artifact(shipped):
    _, folder = shipped
    card = json.loads((folder / "card.json").read_text())
    assert folder.name == "generalist-s3" and card["kind"] == "generalist"
    assert card["training"]["systems"]["sensors"] == [3, 5]
    assert len(card["validation"]["systems"]) == 2 and card["validation"]["ratio_to_greedy"] > 0
    assert "system" not in card and "evaluation" not in card


@pytest.mark.parametrize("source", ["folder", "checkpoint"])
def test_cli_bake_from_folder_and_checkpoint(shipped, generalist_run, tmp_path, source):
    models, folder = shipped
    spec_path = tmp_path / "plant.json"
    generate(6, 3, seed=1000).save(spec_path)
    src = folder if source == "folder" else generalist_run / "checkpoint.pt"
    out = ex.main(["--generalist", str(src), "--system", str(spec_path), "--scenario", "3",
                   "--models", str(tmp_path / "baked"), "--slots", "40", "--baseline-cache", ""])
    card = json.loads((out / "card.json").read_text())
    assert card["baked_from"]["generalist"] == "generalist-s3"
    assert card["baked_from"]["source"] == str(src)
    assert (card["n_sensors"], card["n_channels"], card["virtual_dim"]) == (6, 3, 6 * 5)
    assert card["evaluation"]["slots"] == 40 and "greedy" in card["evaluation"]["results"]
    if source == "checkpoint":
        assert card["onnx"]["max_abs_diff_vs_torch"] <= ex.TOLERANCE
    assert out.name == baked_id("generalist-s3", generate(6, 3, seed=1000))
    # the folder bake and the checkpoint bake are the same graph on the same constants
    actor, _, _ = load_actor(generalist_run / "checkpoint.pt")
    actor.load_system(generate(6, 3, seed=1000))
    assert ex.check_onnx((out / "actor.onnx").read_bytes(), actor, generate(6, 3, seed=1000)) \
        <= ex.TOLERANCE


def test_cli_bake_errors_name_the_problem(shipped, tmp_path):
    _, folder = shipped
    spec_path = tmp_path / "plant.json"
    generate(4, 2, seed=0).save(spec_path)
    with pytest.raises(SystemExit, match="--generalist needs --system"):
        ex.main(["--generalist", str(folder)])
    with pytest.raises(SystemExit, match="--scenario 1: .* scenario-3 generalist"):
        ex.main(["--generalist", str(folder), "--system", str(spec_path), "--scenario", "1",
                 "--no-eval", "--models", str(tmp_path)])
    bad = json.loads(spec_path.read_text())
    bad["radio"]["rate"] = -1
    spec_path.write_text(json.dumps(bad))
    with pytest.raises(SystemExit, match="radio.rate"):
        ex.main(["--generalist", str(folder), "--system", str(spec_path), "--no-eval",
                 "--models", str(tmp_path)])


@pytest.fixture()
def models(shipped, tmp_path):
    """A fresh models folder holding only the generalist."""
    import shutil
    folder = tmp_path / "models"
    shutil.copytree(shipped[1], folder / "generalist-s3")
    return folder


@pytest.fixture()
def service(models):
    with TestClient(create_app(Settings(models_dir=models))) as client:
        yield client, models


def test_service_bakes_and_serves(service):
    client, models = service
    listing = client.get("/v1/models").json()
    assert [g["id"] for g in listing["generalists"]] == ["generalist-s3"]
    assert listing["models"] == []
    spec = generate(6, 3, seed=1001)
    r = client.post("/v1/models", json={"generalist": "generalist-s3", "id": "plant-a",
                                        "system": spec.model_dump(mode="json")})
    assert r.status_code == 201, r.text
    assert r.json()["id"] == "plant-a" and r.json()["n_sensors"] == 6
    served = client.post("/v1/models/plant-a/allocate",
                         json={"aoi": [1, 2, 3, 4, 5, 6], "csi": [[1e-3, 1e-5, 1e-7]] * 6})
    assert served.status_code == 200 and len(served.json()["power_w"]) == 6
    card = client.get("/v1/models/plant-a").json()["card"]
    assert card["baked_from"]["generalist"] == "generalist-s3" and card["recipe"] == "generalist"
    # the same graph as the CLI's bake
    baked = (models / "plant-a" / "actor.onnx").read_bytes()
    graph = (models / "generalist-s3" / "actor.onnx").read_bytes()
    assert baked == bake(graph, spec, 3, "pack")
    again = client.post("/v1/models", json={"generalist": "generalist-s3", "id": "plant-a",
                                            "system": spec.model_dump(mode="json")})
    assert again.status_code == 409 and again.json()["field"] == "id"
    assert client.post("/v1/models/generalist-s3/allocate",
                       json={"aoi": [1] * 6, "csi": [[1e-3] * 3] * 6}).status_code == 404


@pytest.mark.parametrize("edit,status,field", [
    (lambda b: b["system"]["plants"][0].update(A=[[1.0, 2.0], [3.0]]), 422, "system.plants.0.A"),
    (lambda b: b["system"]["radio"].update(rate="fast"), 422, "system.radio.rate"),
    (lambda b: b.pop("system"), 422, "system"),
    (lambda b: b.update(generalist="generalist-s9"), 404, "generalist"),
    (lambda b: b.update(id="../escape"), 422, "id"),
    (lambda b: b.update(extra=1), 422, "extra"),
])
def test_service_bake_rejects_bad_requests(service, edit, status, field):
    client, models = service
    body = {"generalist": "generalist-s3", "system": generate(4, 2, seed=0).model_dump(mode="json")}
    edit(body)
    r = client.post("/v1/models", json=body)
    assert r.status_code == status, r.text
    assert r.json()["field"] == field
    assert sorted(p.name for p in models.iterdir()) == ["generalist-s3"]


def test_service_bake_leaves_nothing_on_a_crash(models, monkeypatch):
    import service.app as service_app

    def crash(staged, *args, **kwargs):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(service_app, "publish", crash)
    app = create_app(Settings(models_dir=models))
    with TestClient(app, raise_server_exceptions=False) as client:
        r = client.post("/v1/models", json={
            "generalist": "generalist-s3", "id": "plant-b",
            "system": generate(4, 2, seed=0).model_dump(mode="json")})
        assert r.status_code == 500 and r.json()["detail"] == "internal error"
        assert sorted(p.name for p in models.iterdir()) == ["generalist-s3"]  # no staging either
        assert "plant-b" not in client.get("/v1/models").text
        assert client.get("/healthz").status_code == 200


def test_service_bake_follows_the_api_key(models):
    app = create_app(Settings(models_dir=models, api_key="k"))
    body = {"generalist": "generalist-s3", "system": generate(4, 2, seed=0).model_dump(mode="json")}
    with TestClient(app) as client:
        assert client.post("/v1/models", json=body).status_code == 401
        r = client.post("/v1/models", json=body, headers={"Authorization": "Bearer k"})
        assert r.status_code == 201

"""The value generalist: fitted to other systems' optimum, exported, baked (CLI and service)."""

import copy
import json
import warnings
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from core.artifact import GeneralistCard, open_session  # noqa: E402
from core.bake import GENERALIST_INPUTS, bake  # noqa: E402
from core.optimal import CappedMDP  # noqa: E402
from core.spec import generate  # noqa: E402
from service.app import create_app  # noqa: E402
from service.settings import Settings  # noqa: E402
from training import export as ex  # noqa: E402
from training import value_generalist as vg  # noqa: E402

pytestmark = pytest.mark.slow  # trains, exports and starts the app

with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message=".*httpx2.*")
    from fastapi.testclient import TestClient  # noqa: E402

TINY = vg.ValueGeneralistConfig(pool=2, rows=0, members=2, hidden=16, epochs=2, aoi_cap=12,
                                validate=1, tune_epochs=2, tune_states=64)


@pytest.fixture(scope="module")
def learned():
    return vg.learn(TINY, log=lambda line: None)


@pytest.fixture(scope="module")
def shipped(learned, tmp_path_factory):
    critic, record = learned
    models = tmp_path_factory.mktemp("models")
    return vg.export(critic, TINY, record, "generalist-s2value-n2-m1", models), models


def test_training_rows_are_what_the_graph_reads(learned):
    """The fit's inputs at an after-state are those forward builds for it (no skew between
    training and serving), and forward is exp of the members' mean."""
    critic, _ = learned
    spec = vg.pool_system(TINY, 1)
    x, target = vg.optimum_data(critic, vg.solve(spec, TINY), TINY)
    mdp = CappedMDP(spec, TINY.scenario, TINY.aoi_cap)
    assert x.shape[0] == target.shape[0] == mdp.aoi.shape[0] * mdp.gains.shape[0]
    assert float(target.min()) == 0.0  # log(1 + h - min h)
    critic.set_system(spec)
    rng = np.random.default_rng(0)
    n_aoi = mdp.aoi.shape[0]
    g, t = rng.integers(mdp.gains.shape[0], size=5), rng.integers(n_aoi, size=5)
    aoi = mdp.aoi[t].astype(np.float32)
    q = critic.q(aoi, mdp.csi[g])  # outcome 0 delivers nothing: the AoI goes to tau + 1
    after = np.minimum(aoi + 1, TINY.aoi_cap)
    row = np.array([np.flatnonzero((mdp.aoi == a).all(1))[0] for a in after])
    with torch.no_grad():
        means = [critic.nets[i](x[g * n_aoi + row])[:, 0] for i in (0, 1)]
    np.testing.assert_allclose(q[:, 0], np.exp(((means[0] + means[1]) / 2).numpy()), rtol=1e-5)
    # rows: a subset of those, drawn without replacement from the seed
    x_s, target_s = vg.optimum_data(critic, vg.solve(spec, TINY), replace(TINY, rows=100), seed=3)
    drawn = np.sort(np.random.default_rng(3).choice(len(target), 100, replace=False))
    torch.testing.assert_close(x_s, x[drawn])
    torch.testing.assert_close(target_s, target[drawn])


def test_decisions_price_every_action_by_the_optimum(learned):
    """The tune's data: each action's regret over the state's best is the optimum's own
    after-state values weighed by the action's outcome law (core.optimal's after_values, the
    value mapping's path), the optimum's action has none, and the soft-min of the exact
    values at a small temperature has none either; half the states are the optimum's."""
    critic, _ = learned
    solved = vg.solve(vg.pool_system(TINY, 1), TINY)
    mdp = solved.mdp
    data = vg.decision_data(critic, solved, TINY, seed=4)
    g, t = data["state"].numpy().T
    after = mdp.after_values(solved.solution.value[0])(mdp.aoi[t], mdp.csi[g])  # (S, O)
    q = np.einsum("sao,so->sa", mdp.action_laws()[g], after) / solved.solution.cost
    np.testing.assert_allclose(data["regret"].numpy() * data["scale"].numpy(),
                               q - q.min(1, keepdims=True), atol=1e-5, rtol=1e-4)
    best = data["regret"].numpy()[np.arange(len(g)), solved.solution.policy[g, t]]
    assert np.abs(best).max() < 1e-5 and data["regret"].min() >= 0
    exact = vg.decision_regret(data["target"], data, temperature=1e-6)
    assert float(exact.max()) < 1e-5
    worst = data["regret"].argmax(1)  # a critic that prefers each state's worst action
    prefer = torch.zeros_like(data["law"][:, :, 0]).scatter(1, worst[:, None], 1.0)
    fooled = torch.log(torch.einsum("sa,sao->so", 1.0 - prefer, data["law"]) + 1e-3)
    assert float(vg.decision_regret(fooled, data, 1e-6).mean()) > 0
    share = mdp.stationary(mdp.table_law(solved.solution.policy)).reshape(-1)
    drawn = share[g[:TINY.tune_states // 2] * mdp.n_aoi_states + t[:TINY.tune_states // 2]]
    assert drawn.min() > 0 and drawn.mean() > 5 * share.mean()


def test_tune_lowers_the_regret_of_its_decisions(learned):
    critic, _ = learned
    critic = copy.deepcopy(critic)
    cfg = replace(TINY, tune_states=256, batch=64, tune_lr=1e-2, tune_epochs=6)
    decisions = [vg.decision_data(critic, vg.solve(vg.pool_system(cfg, k), cfg), cfg, k)
                 for k in range(cfg.pool)]

    def regret():
        with torch.no_grad():
            return np.mean([float(vg.decision_regret(critic.log_value(
                d["x"].flatten(0, 1)).reshape(d["target"].shape), d, cfg.tune_temperature
            ).mean()) for d in decisions])
    before = regret()
    epochs = vg.tune(critic, decisions, cfg, log=lambda line: None)
    assert len(epochs) == 6 and regret() < 0.8 * before


def test_export_writes_a_generalist_that_bakes_to_the_torch_critic(learned, shipped):
    critic, _ = learned
    folder, _ = shipped
    card = GeneralistCard.model_validate(json.loads((folder / "card.json").read_text()))
    assert card.kind == "generalist" and card.mapping == "value" and card.policy == "critic"
    graph = (folder / "actor.onnx").read_bytes()
    names = [i.name for i in open_session(graph).get_inputs()]
    assert tuple(names) == GENERALIST_INPUTS[2]
    validation = card.model_dump()["validation"]
    assert len(validation["systems"]) == 1 and validation["mean"] >= 1.0 - 1e-9
    spec = generate(2, 1, seed=5, gain_levels="transition")  # not a pool draw
    critic.set_system(spec)
    assert ex.check_graph(bake(graph, spec, 2, "value"), critic, spec, relative=True) < 1e-4


def test_init_tunes_the_members_of_an_exported_generalist(learned, shipped, tmp_path):
    """``--init``: the members read back from the graph are the exported critic's, and the
    tuned generalist's card names where its members came from."""
    critic, record = learned
    folder, _ = shipped
    assert [e["epoch"] for e in record["tune"]] == [0, 1]
    back = vg.load_members(folder / "actor.onnx", TINY)
    spec = generate(2, 1, seed=5, gain_levels="transition")
    critic.set_system(spec)
    back.set_system(spec)
    aoi, csi = np.array([[1.0, 4.0], [7.0, 2.0]]), np.full((2, 2, 1), 3e-8)
    np.testing.assert_allclose(back.q(aoi, csi), critic.q(aoi, csi), rtol=1e-6)
    out = vg.main(["--id", "tuned", "--models-dir", str(tmp_path), "--init", str(folder),
                   "--set", "tune_epochs=1"])
    training = json.loads((out / "card.json").read_text())["training"]
    assert training["members_from"]["last_losses"] == record["last_losses"]
    assert len(training["tune"]) == 1 and "--init" in training["command"]
    with pytest.raises(SystemExit, match="^error: init: .*tune_epochs is 0"):
        vg.main(["--id", "x", "--models-dir", str(tmp_path), "--init", str(folder),
                 "--set", "tune_epochs=0"])
    with pytest.raises(SystemExit, match="^error: init: .*not a value generalist"):
        vg.main(["--id", "x", "--models-dir", str(tmp_path), "--init", "models/s2-n10-m5"])
    with pytest.raises(SystemExit, match="^error: init: .*no member 0 of hidden 32"):
        vg.main(["--id", "x", "--models-dir", str(tmp_path), "--init", str(folder),
                 "--set", "hidden=32"])


def test_bake_refuses_another_size(shipped):
    folder, _ = shipped
    graph = (folder / "actor.onnx").read_bytes()
    with pytest.raises(ValueError, match=r"^system\.plants: .*2 sensors.*has 3"):
        bake(graph, generate(3, 1, seed=0, gain_levels="transition"), 2, "value")
    with pytest.raises(ValueError, match=r"^system\.channel\.transitions: .*1 channels.*has 2"):
        bake(graph, generate(2, 2, seed=0, gain_levels="transition"), 2, "value")


def test_cli_bakes_and_names_bad_settings(shipped, tmp_path):
    folder, models = shipped
    spec_path = tmp_path / "plant.json"
    spec_path.write_text(generate(2, 1, seed=6, gain_levels="transition").to_json())
    out = ex.main(["--generalist", str(folder), "--system", str(spec_path), "--no-eval",
                   "--models", str(tmp_path), "--id", "plant-v"])
    assert json.loads((out / "card.json").read_text())["mapping"] == "value"
    with pytest.raises(SystemExit, match="not a ValueGeneralistConfig field"):
        vg.main(["--id", "x", "--models-dir", str(tmp_path), "--set", "members_=2"])


def test_service_bakes_and_serves_it_and_names_a_wrong_size(shipped, tmp_path):
    import shutil
    folder, _ = shipped
    models = tmp_path / "models"
    shutil.copytree(folder, models / folder.name)
    with TestClient(create_app(Settings(models_dir=models))) as client:
        spec = generate(2, 1, seed=7, gain_levels="transition")
        r = client.post("/v1/models", json={"generalist": folder.name, "id": "plant-v",
                                            "system": spec.model_dump(mode="json")})
        assert r.status_code == 201, r.text
        served = client.post("/v1/models/plant-v/allocate",
                             json={"aoi": [3, 1], "csi": [[1e-7], [1e-8]]})
        assert served.status_code == 200 and len(served.json()["power_w"]) == 2
        wrong = client.post("/v1/models", json={
            "generalist": folder.name,
            "system": generate(3, 1, seed=0, gain_levels="transition").model_dump(mode="json")})
        assert wrong.status_code == 422 and wrong.json()["field"] == "system.plants", wrong.text
        assert sorted(p.name for p in models.iterdir()) == [folder.name, "plant-v"]

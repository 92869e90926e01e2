"""The value generalist: fitted to other systems' optimum, exported, baked (CLI and service)."""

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
                                validate=1)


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
    x, target = vg.optimum_data(critic, spec, TINY)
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
    x_s, target_s = vg.optimum_data(critic, spec, replace(TINY, rows=100), seed=3)
    drawn = np.sort(np.random.default_rng(3).choice(len(target), 100, replace=False))
    torch.testing.assert_close(x_s, x[drawn])
    torch.testing.assert_close(target_s, target[drawn])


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

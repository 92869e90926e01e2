"""The exported actor: DESIGN names and shapes, dynamic batch, one self-contained file, and
onnxruntime equal to torch within 1e-5 (SB3's export recipe, checked)."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")
onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from core.mapping import virtual_dim  # noqa: E402
from core.spec import generate  # noqa: E402
from training.export import DeployedActor, check_onnx, random_states, to_onnx_bytes  # noqa: E402
from training.ppo import PPOConfig, make_actor  # noqa: E402


@pytest.fixture(scope="module", params=[(3, "proposed", "mlp"), (1, "proposed", "mlp"),
                                        (1, "assign", "pairs"), (2, "pack", "pairs"), (2, "choice", "pairs"),
                                        (3, "proposed", "pairs")])
def exported(request):
    scenario, mapping, structure = request.param
    n, m = 4, 3
    spec = generate(n, m, seed=2)
    cfg = PPOConfig.build(scenario=scenario, n_sensors=n, n_channels=m, mapping=mapping,
                          actor=structure, pair_hidden=16).finalize()
    torch.manual_seed(0)
    actor = make_actor(cfg, spec)
    # Push the weights away from the near-zero head init so the comparison is not trivial.
    with torch.no_grad():
        for p in actor.parameters():
            p.add_(0.05 * torch.randn_like(p))
    actor.eval()
    return spec, cfg, actor, to_onnx_bytes(actor, n, m)


def test_names_shapes_and_single_file(exported):
    spec, cfg, _, data = exported
    model = onnx.load_from_string(data)
    onnx.checker.check_model(model, full_check=True)
    ins = {i.name: i.type.tensor_type for i in model.graph.input}
    assert sorted(ins) == ["aoi", "csi"]
    assert [o.name for o in model.graph.output] == ["action"]
    for name, dims in (("aoi", [cfg.n_sensors]), ("csi", [cfg.n_sensors, cfg.n_channels])):
        shape = ins[name].shape.dim
        assert shape[0].dim_param  # symbolic batch axis
        assert [d.dim_value for d in shape[1:]] == dims
        assert ins[name].elem_type == onnx.TensorProto.FLOAT
    out = model.graph.output[0].type.tensor_type.shape.dim
    assert out[0].dim_param and out[1].dim_value == virtual_dim(cfg.scenario, 4, 3, cfg.mapping)
    # weights embedded: no initializer points at external data
    assert all(t.data_location != onnx.TensorProto.EXTERNAL for t in model.graph.initializer)


@pytest.mark.parametrize("batch", [1, 5, 300])
def test_onnxruntime_matches_torch(exported, batch):
    spec, cfg, actor, data = exported
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    aoi, csi = random_states(spec, batch, np.random.default_rng(batch))
    got = sess.run(["action"], {"aoi": aoi, "csi": csi})[0]
    with torch.no_grad():
        want = DeployedActor(actor)(torch.from_numpy(aoi), torch.from_numpy(csi)).numpy()
    assert got.shape == (batch, cfg.action_dim) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=1e-5, rtol=0)
    assert np.abs(got).max() <= 1.0  # tanh mean


def test_normalisation_is_inside_the_graph(exported):
    """The graph takes raw gains and normalises them itself: on raw inputs it equals the torch
    network applied to the normalised features, and fed pre-normalised inputs it differs."""
    spec, cfg, actor, data = exported
    model = onnx.load_from_string(data)
    # weights embedded: no initializer points at external data
    assert all(t.data_location != onnx.TensorProto.EXTERNAL for t in model.graph.initializer)
    sess = ort.InferenceSession(data, providers=["CPUExecutionProvider"])
    aoi, csi = random_states(spec, 64, np.random.default_rng(3))
    raw = sess.run(["action"], {"aoi": aoi, "csi": csi})[0]
    n, m = cfg.n_sensors, cfg.n_channels
    if cfg.actor == "mlp":
        assert cfg.obs_norm == "log"
        with torch.no_grad():
            feats = actor.norm(torch.from_numpy(aoi), torch.from_numpy(csi))
            net = torch.tanh(actor.mean_head(actor.body(feats))).numpy()
        np.testing.assert_allclose(raw, net, atol=1e-5, rtol=0)
        pre_aoi = feats[:, :n].numpy()
        pre_csi = np.abs(feats[:, n:].numpy()).reshape(-1, n, m) + 1e-3  # valid positive gains
    else:  # the pairs actor reads log10 of the gains in the graph
        pre_aoi, pre_csi = aoi, -np.log10(csi) / 10
    pre = sess.run(["action"], {"aoi": pre_aoi.astype(np.float32),
                                "csi": pre_csi.astype(np.float32)})[0]
    assert np.all(np.isfinite(pre)) and np.abs(pre - raw).max() > 1e-3


def test_check_onnx_accepts_and_reports_difference(exported):
    spec, _, actor, data = exported
    assert check_onnx(data, actor, spec) <= 1e-5


def test_check_onnx_refuses_a_graph_that_is_not_the_actors(exported):
    import copy
    spec, _, actor, data = exported
    other = copy.deepcopy(actor)
    with torch.no_grad():
        for p in other.parameters():
            p.add_(0.05)
    with pytest.raises(ValueError, match="differs from torch"):
        check_onnx(data, other, spec)


def test_verdict_of_a_diverging_actor_is_a_sentence():
    from training.export import verdict
    ev = {"results": {"ppo": {"mean": "inf"}, "greedy": {"mean": 57.2},
                      "round_robin": {"mean": 77.7}},
          "best_baseline": "greedy", "lower_bounds": {"floor": 39.7}}
    assert "FALLS SHORT" in verdict(ev) and "inf" in verdict(ev)
    ev["results"]["ppo"]["mean"] = 57.3
    assert "within 1%" in verdict(ev)
    ev["results"]["ppo"]["mean"] = 57.2
    assert "ties the best baseline (greedy" in verdict(ev) and "-0.00" not in verdict(ev)
    ev["results"]["ppo"]["mean"] = 50.0
    assert "beats the best baseline (greedy, 57.200) by 12.59%" in verdict(ev)


def test_a_clean_export_warns_nothing(exported):
    spec, cfg, actor, _ = exported
    import warnings
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        to_onnx_bytes(actor, spec.n_sensors, spec.n_channels)
    assert [str(w.message) for w in seen] == []

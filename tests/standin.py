"""Stand-in model folders: a valid ``actor.onnx`` + ``card.json`` without any training, and the
folder of good and broken stand-ins the service tests load (:func:`build_models`).

Test and benchmark tooling, not part of any package (the shipped models come from the training
package). The actor honours the artifact contract of DESIGN ("The artifacts in models/"): inputs ``aoi`` float32
[batch, N] and ``csi`` float32 [batch, N, M] (raw power gains), output ``action`` float32
[batch, D]; the observation normalisation (log10 of the gains) is inside the graph. The
network is an MLP with random weights: ``tanh`` hidden layers and a ``tanh`` mean head.

Needs the ``onnx`` package (the training and service extras).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from core import __version__
from core.artifact import Card
from core.mapping import virtual_dim
from core.plant import MAX_AOI
from core.policies import BASELINES
from core.spec import SystemSpec, generate

OPSET = 17


def actor_model(n_sensors: int, n_channels: int, out_dim: int, hidden=(16,), seed: int = 0,
                input_dims: tuple[int, int] | None = None, scale: float = 1.0):
    """An ``onnx.ModelProto``: action = tanh(W_L ... tanh(W_1 x + b_1) ... + b_L).

    ``x = [aoi / 10, (log10 csi + 4.5) / 3.5]`` (sensor-major, like the env's observation).
    ``input_dims`` overrides the (N, M) written into the input shapes (to build inconsistent
    artifacts); ``scale`` multiplies the random weights.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    n_in, m_in = input_dims or (n_sensors, n_channels)
    rng = np.random.default_rng(seed)
    widths = [n_sensors * (n_channels + 1), *hidden, out_dim]
    inits = [numpy_helper.from_array(np.array([0, n_sensors * n_channels], dtype=np.int64),
                                     "flat_shape"),
             numpy_helper.from_array(np.array(0.1, dtype=np.float32), "aoi_scale"),
             numpy_helper.from_array(np.array(1.0 / (3.5 * math.log(10.0)), dtype=np.float32),
                                     "log_scale"),
             numpy_helper.from_array(np.array(4.5 / 3.5, dtype=np.float32), "log_shift")]
    nodes = [
        helper.make_node("Reshape", ["csi", "flat_shape"], ["csi_flat"]),
        helper.make_node("Log", ["csi_flat"], ["csi_ln"]),
        helper.make_node("Mul", ["csi_ln", "log_scale"], ["csi_scaled"]),
        helper.make_node("Add", ["csi_scaled", "log_shift"], ["csi_feat"]),
        helper.make_node("Mul", ["aoi", "aoi_scale"], ["aoi_feat"]),
        helper.make_node("Concat", ["aoi_feat", "csi_feat"], ["h0"], axis=1),
    ]
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:])):
        w = (scale * rng.normal(0.0, 1.0 / math.sqrt(a), (a, b))).astype(np.float32)
        inits += [numpy_helper.from_array(w, f"w{i}"),
                  numpy_helper.from_array((0.1 * rng.normal(size=b)).astype(np.float32), f"b{i}")]
        nodes += [helper.make_node("MatMul", [f"h{i}", f"w{i}"], [f"z{i}"]),
                  helper.make_node("Add", [f"z{i}", f"b{i}"], [f"y{i}"])]
        last = i == len(widths) - 2
        nodes.append(helper.make_node("Tanh", [f"y{i}"], ["action" if last else f"h{i + 1}"]))
    graph = helper.make_graph(
        nodes, "standin_actor",
        [helper.make_tensor_value_info("aoi", TensorProto.FLOAT, ["batch", n_in]),
         helper.make_tensor_value_info("csi", TensorProto.FLOAT, ["batch", n_in, m_in])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", out_dim])],
        inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="tests.standin")
    model.ir_version = 8
    onnx.checker.check_model(model, full_check=True)
    return model


def card(model_id: str, scenario: int, spec, mapping: str = "proposed", **extra) -> dict:
    """A card.json dict for ``spec`` (a core.spec.SystemSpec)."""
    n, m = spec.n_sensors, spec.n_channels
    return Card.model_validate({
        "id": model_id, "scenario": scenario, "mapping": mapping, "policy": "untrained",
        "n_sensors": n, "n_channels": m, "virtual_dim": virtual_dim(scenario, n, m, mapping),
        "system": json.loads(spec.to_json()), "training": {"note": "stand-in, untrained"},
        "evaluation": {}, "version": __version__, **extra}).model_dump(mode="json",
                                                                        exclude_none=True)


def write_model(root, model_id: str, scenario: int, n_sensors: int, n_channels: int, *,
                mapping: str = "proposed", seed: int = 0, hidden=(16,), spec=None) -> Path:
    """Write ``root/model_id/{actor.onnx, card.json}``; returns the folder."""
    spec = generate(n_sensors, n_channels, seed) if spec is None else spec
    d = virtual_dim(scenario, n_sensors, n_channels, mapping)
    folder = Path(root) / model_id
    folder.mkdir(parents=True, exist_ok=True)
    model = actor_model(n_sensors, n_channels, d, hidden=hidden, seed=seed)
    (folder / "actor.onnx").write_bytes(model.SerializeToString())
    (folder / "card.json").write_text(json.dumps(card(model_id, scenario, spec, mapping)))
    return folder


#: The size of most stand-ins of :func:`build_models`.
N, M = 4, 2
#: id -> (scenario, mapping, N, M) of the servable stand-ins.
GOOD = {
    "s1-n4-m2": (1, "proposed", N, M),
    "s2-n4-m2": (2, "proposed", N, M),
    "s2naive-n4-m2": (2, "naive", N, M),
    "s3-n4-m2": (3, "proposed", N, M),
    "s3-n5-m3": (3, "proposed", 5, 3),
    "s1assign-n4-m2": (1, "assign", N, M),
    "s2pack-n4-m2": (2, "pack", N, M),
    "s3pack-n5-m3": (3, "pack", 5, 3),
    "s2choice-n4-m2": (2, "choice", N, M),
    "s2value-n3-m1": (2, "value", 3, 1),
}
#: id -> a word the logged reason must contain.
BAD = {
    "no-actor": "actor.onnx: missing",
    "garbage-actor": "onnxruntime cannot load it",
    "onnx-n-mismatch": "input 'aoi' has shape",
    "wrong-output": "output 'action' has shape",
    "wrong-output-symbolic": "for a batch of 2",
    "card-n-mismatch": "n_sensors = 5 but the system has 4",
    "card-dim-mismatch": "virtual_dim = 7",
    "bad-json": "not valid JSON",
    "no-card": "card.json: missing",
    "id-mismatch": "does not match the folder name",
    "bad-spec": "system.plants.0.A",
    "naive-s3": "naive",
    "missing-field": "scenario",
}


def _write(folder: Path, model=None, card_obj=None, raw_card: str | None = None) -> None:
    folder.mkdir(parents=True)
    if model is not None:
        (folder / "actor.onnx").write_bytes(model if isinstance(model, bytes)
                                            else model.SerializeToString())
    if raw_card is not None:
        (folder / "card.json").write_text(raw_card)
    elif card_obj is not None:
        (folder / "card.json").write_text(json.dumps(card_obj))


def _flatten_actor():
    """action = csi reshaped to [batch, N M]: all dims symbolic, so only a run shows D = 8."""
    from onnx import TensorProto, helper, numpy_helper

    shape = numpy_helper.from_array(np.array([0, -1], dtype=np.int64), "shape")
    nodes = [helper.make_node("Reshape", ["csi", "shape"], ["flat"]),
             helper.make_node("ReduceSum", ["aoi"], ["total"], keepdims=1),
             helper.make_node("Mul", ["flat", "total"], ["scaled"]),
             helper.make_node("Tanh", ["scaled"], ["action"])]
    graph = helper.make_graph(
        nodes, "flatten",
        [helper.make_tensor_value_info("aoi", TensorProto.FLOAT, ["batch", "n"]),
         helper.make_tensor_value_info("csi", TensorProto.FLOAT, ["batch", "n", "m"])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", "d"])], [shape])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model


def build_models(root: Path, only=None) -> Path:
    """Write the GOOD and BAD folders (or those named in ``only``) under ``root``."""
    spec = generate(N, M, 0)
    d2 = virtual_dim(2, N, M)
    good_actor = actor_model(N, M, d2)

    def bad_spec():
        broken = card("bad-spec", 2, spec)
        broken["system"]["plants"][0]["A"] = [[1.1, 0.2, 0.0], [0.0, 0.9, 0.0]]
        return broken

    def incomplete():
        c = card("missing-field", 2, spec)
        del c["scenario"]
        return c

    bad = {
        "no-actor": lambda: dict(card_obj=card("no-actor", 2, spec)),
        "garbage-actor": lambda: dict(model=np.random.default_rng(0).bytes(512),
                                      card_obj=card("garbage-actor", 2, spec)),
        "onnx-n-mismatch": lambda: dict(model=actor_model(N + 1, M, d2, input_dims=(N + 1, M)),
                                        card_obj=card("onnx-n-mismatch", 2, spec)),
        "wrong-output": lambda: dict(model=actor_model(N, M, d2 + 1),
                                     card_obj=card("wrong-output", 2, spec)),
        "wrong-output-symbolic": lambda: dict(model=_flatten_actor(),
                                              card_obj=card("wrong-output-symbolic", 2, spec)),
        "card-n-mismatch": lambda: dict(model=good_actor, card_obj=card(
            "card-n-mismatch", 2, spec, n_sensors=5)),
        "card-dim-mismatch": lambda: dict(model=good_actor, card_obj=card(
            "card-dim-mismatch", 2, spec, virtual_dim=7)),
        "bad-json": lambda: dict(model=good_actor, raw_card='{"id": "bad-json", "scenario": '),
        "no-card": lambda: dict(model=good_actor),
        "id-mismatch": lambda: dict(model=good_actor, card_obj=card("someone-else", 2, spec)),
        "bad-spec": lambda: dict(model=good_actor, card_obj=bad_spec()),
        "naive-s3": lambda: dict(model=actor_model(N, M, virtual_dim(3, N, M)),
                                 card_obj={**card("naive-s3", 3, spec), "mapping": "naive"}),
        "missing-field": lambda: dict(model=good_actor, card_obj=incomplete()),
    }
    assert set(bad) == set(BAD)
    for i, (mid, (scenario, mapping, n, m)) in enumerate(GOOD.items()):
        if only is None or mid in only:
            write_model(root, mid, scenario, n, m, mapping=mapping, seed=i,
                        spec=spec if (n, m) == (N, M) else None)
    for mid, make in bad.items():
        if only is None or mid in only:
            _write(root / mid, **make())
    (root / "README.txt").write_text("not a model folder: ignored")
    (root / ".hidden").mkdir(exist_ok=True)
    return root


def state(model_id: str, rng: np.random.Generator, batch: int | None = None) -> dict:
    """A random request body for a GOOD model: AoI 0..20, gains from the default levels."""
    _, _, n, m = GOOD[model_id]
    shape = () if batch is None else (batch,)
    levels = np.array([1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1])
    return {"aoi": rng.integers(0, 21, (*shape, n)).tolist(),
            "csi": levels[rng.integers(0, len(levels), (*shape, n, m))].tolist()}


def costly_plant_bake() -> bytes:
    """A hostile bake body: one 600-state plant, ``A`` diagonal with 300 eigenvalues >= 1,
    ``C`` a row of ones (validating it took the service 121 s before the size bounds)."""
    spec = generate(1, 1, seed=0).model_dump(mode="json")
    a = np.diag(np.r_[np.full(300, 1.01), np.full(300, 0.5)])
    spec["plants"] = [{"A": a.tolist(), "C": [[1.0] * 600], "W": np.eye(600).tolist(),
                       "V": [[1.0]]}]
    return json.dumps({"generalist": "generalist-s3", "system": spec}).encode()


def rss_mb(pid: int, key: str = "VmRSS") -> float:
    """A process's resident memory (``VmRSS``) or its peak (``VmHWM``), MB, from /proc."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
    raise KeyError(key)


# ------------------------------------------------------------- the service tests' requests

JSON = {"content-type": "application/json"}
POLICIES = ("actor", *BASELINES)  # spelled out: core.policies.POLICIES is under test


def card_of(models_dir, model_id) -> dict:
    return json.loads((Path(models_dir) / model_id / "card.json").read_text())


def spec_of(models_dir, model_id) -> SystemSpec:
    return SystemSpec.model_validate(card_of(models_dir, model_id)["system"])


def good_body() -> dict:
    """A valid allocate body for ``s2-n4-m2``."""
    return state("s2-n4-m2", np.random.default_rng(9))


#: (the field a 422 must name, a change that makes :func:`good_body` wrong there)
BAD_BODIES = [
    ("aoi", lambda b: {**b, "aoi": b["aoi"][:3]}),  # wrong N
    ("aoi", lambda b: {**b, "aoi": b["aoi"] + [1]}),
    ("csi", lambda b: {**b, "csi": b["csi"][:3]}),
    ("csi[2]", lambda b: {**b, "csi": b["csi"][:2] + [[1e-3]] + b["csi"][3:]}),  # wrong M
    ("csi[0]", lambda b: {**b, "csi": [[1e-3, 1e-3, 1e-3]] + b["csi"][1:]}),
    ("aoi[1]", lambda b: {**b, "aoi": [1, -1, 2, 3]}),  # negative AoI
    ("aoi[0]", lambda b: {**b, "aoi": [MAX_AOI + 1, 1, 2, 3]}),
    ("aoi[2]", lambda b: {**b, "aoi": [1, 2, 2.5, 3]}),  # wrong types
    ("aoi[0]", lambda b: {**b, "aoi": ["1", 2, 3, 4]}),
    ("aoi[3]", lambda b: {**b, "aoi": [1, 2, 3, True]}),
    ("aoi", lambda b: {**b, "aoi": "1,2,3,4"}),
    ("csi[1][0]", lambda b: {**b, "csi": [b["csi"][0], [0.0, 1e-3]] + b["csi"][2:]}),
    ("csi[1][1]", lambda b: {**b, "csi": [b["csi"][0], [1e-3, -1e-3]] + b["csi"][2:]}),
    ("csi[0][0]", lambda b: {**b, "csi": [["x", 1e-3]] + b["csi"][1:]}),
    ("csi[0]", lambda b: {**b, "csi": [1e-3] + b["csi"][1:]}),
    ("slot", lambda b: {**b, "slot": -1}),
    ("slot", lambda b: {**b, "slot": "3"}),
    ("aoi", lambda b: {"csi": b["csi"]}),  # missing field
    ("extra", lambda b: {**b, "extra": 1}),  # unknown field (typo of a real one, say)
]

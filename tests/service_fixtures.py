"""Fixtures of the service tests: a models folder of tiny stand-in actors, good and broken."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pytest

from core.mapping import virtual_dim
from core.spec import generate
from service.standin import actor_model, card, write_model

with warnings.catch_warnings():  # starlette's TestClient prefers httpx2; httpx still works
    warnings.filterwarnings("ignore", message=".*httpx2.*")
    from fastapi.testclient import TestClient  # noqa: F401  (re-exported for the tests)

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


_BUILT: dict[int, Path] = {}


@pytest.fixture(scope="session")
def models_dir(tmp_path_factory) -> Path:
    """The GOOD and BAD folders, built once per session (this fixture is imported by several
    test modules, each of which gets its own copy of the fixture: they share the folder)."""
    key = id(tmp_path_factory)
    if key not in _BUILT:
        _BUILT[key] = build_models(tmp_path_factory.mktemp("models"))
    return _BUILT[key]


def state(model_id: str, rng: np.random.Generator, batch: int | None = None) -> dict:
    """A random request body for a GOOD model: AoI 0..20, gains from the default levels."""
    _, _, n, m = GOOD[model_id]
    shape = () if batch is None else (batch,)
    levels = np.array([1e-8, 1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1])
    return {"aoi": rng.integers(0, 21, (*shape, n)).tolist(),
            "csi": levels[rng.integers(0, len(levels), (*shape, n, m))].tolist()}

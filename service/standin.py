"""Stand-in model folders: a valid ``actor.onnx`` + ``card.json`` without any training.

For tests and benchmarks (the shipped models come from the training package). The actor
honours the artifact contract of DESIGN ("The artifacts in models/"): inputs ``aoi`` float32
[batch, N] and ``csi`` float32 [batch, N, M] (raw power gains), output ``action`` float32
[batch, D]; the observation normalisation (log10 of the gains) is inside the graph. The
network is an MLP with random weights: ``tanh`` hidden layers and a ``tanh`` mean head.

Needs the ``onnx`` package (the training and dev extras), which the service itself does not.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from core import __version__
from core.mapping import virtual_dim
from core.spec import generate

OPSET = 17


def paper_hidden(n_sensors: int, n_channels: int) -> list[int]:
    """The paper's actor widths ceil(70 K), ceil(50 K), ceil(30 K), K = sqrt(N/M) log2(M+1)."""
    k = math.sqrt(n_sensors / n_channels) * math.log2(n_channels + 1)
    return [math.ceil(c * k) for c in (70, 50, 30)]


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
                              producer_name="service.standin")
    model.ir_version = 8
    onnx.checker.check_model(model, full_check=True)
    return model


def card(model_id: str, scenario: int, spec, mapping: str = "proposed", **extra) -> dict:
    """A card.json dict for ``spec`` (a core.spec.SystemSpec)."""
    n, m = spec.n_sensors, spec.n_channels
    return {"id": model_id, "scenario": scenario, "mapping": mapping, "policy": "untrained",
            "n_sensors": n, "n_channels": m, "virtual_dim": virtual_dim(scenario, n, m, mapping),
            "system": json.loads(spec.to_json()), "training": {"note": "stand-in, untrained"},
            "evaluation": {}, "version": __version__, **extra}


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

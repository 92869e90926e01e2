"""Baking: a generalist actor graph plus one system's constants -> that system's actor.

A generalist ``actor.onnx`` (``models/generalist-sS``) takes, besides ``aoi`` [batch, N] and
``csi`` [batch, N, M], the system constants of :mod:`core.features` as inputs, with N and M
symbolic. Baking makes those inputs initializers holding the system's values and fixes N and M,
which gives an ordinary artifact (DESIGN, "The artifacts in models/"): no training, no torch,
and the same bytes whether the CLI (``python -m training.export --generalist``) or the service
(``POST /v1/models``) bakes.

onnx is imported where it is used: core's own dependencies are numpy and scipy, and baking
runs only where the training or service extras (which bring onnx) are installed.
"""

from __future__ import annotations

import hashlib

from core.artifact import Card
from core.features import constant_names, feature_constants
from core.mapping import virtual_dim

#: The inputs a generalist graph may have: with or without the next-slot constants, or those
#: of a value generalist.
GENERALIST_INPUTS = tuple(("aoi", "csi", *constant_names(next_slot, value))
                          for next_slot, value in ((False, False), (True, False), (True, True)))


def bake(generalist: bytes, spec, scenario: int, mapping: str, costs=None) -> bytes:
    """The ONNX bytes of ``generalist`` (a generalist graph) baked for ``spec``.

    Parameters
    ----------
    generalist : a serialised generalist graph (inputs: one of :data:`GENERALIST_INPUTS`).
    spec : core.spec.SystemSpec of the target system (N sensors, M channels).
    scenario, mapping : the generalist's, fixing the output width D.
    costs : optional core.plant.CostTable of ``spec``.

    Returns the serialised model: inputs ``aoi`` [batch, N], ``csi`` [batch, N, M], output
    ``action`` [batch, D]; raises ValueError if ``generalist`` is not a generalist graph, or
    if it is one of a fixed size (N, M) (a value generalist) that ``spec`` has not, the message
    starting with the field of the spec that differs (``system.plants``,
    ``system.channel.transitions``) and a colon.
    """
    import onnx
    from onnx import numpy_helper
    model = onnx.load_from_string(generalist)
    graph = model.graph
    constants = generalist_constants([i.name for i in graph.input])
    n, m = spec.n_sensors, spec.n_channels
    check_size(graph, n, m)
    values = feature_constants(spec, costs)
    keep = [i for i in graph.input if i.name in ("aoi", "csi")]
    del graph.input[:]
    graph.input.extend(keep)
    for value in graph.input:  # the copies that extend() made
        _fix_dims(value, [n] if value.name == "aoi" else [n, m])
    for out in graph.output:
        _fix_dims(out, [virtual_dim(scenario, n, m, mapping)])
    graph.initializer.extend(numpy_helper.from_array(values[name], name) for name in constants)
    del graph.value_info[:]  # symbolic shapes of the generalist; onnxruntime infers them anew
    return model.SerializeToString()


def generalist_constants(names) -> tuple[str, ...]:
    """The constants (``core.features``) of a generalist graph whose inputs are ``names``;
    ValueError if those are not one of :data:`GENERALIST_INPUTS`."""
    for want in GENERALIST_INPUTS:
        if sorted(names) == sorted(want):
            return want[2:]
    raise ValueError(f"generalist: graph inputs are {list(names)}, expected "
                     + " or ".join(str(list(want)) for want in GENERALIST_INPUTS))


def check_size(graph, n_sensors: int, n_channels: int) -> None:
    """ValueError (:func:`bake`'s) where a generalist ``graph``'s ``csi`` input has a fixed N or
    M other than the system's."""
    csi = next(i for i in graph.input if i.name == "csi").type.tensor_type.shape.dim
    for axis, field, what, have in ((1, "system.plants", "sensors", n_sensors),
                                    (2, "system.channel.transitions", "channels", n_channels)):
        fixed = csi[axis].dim_value if len(csi) == 3 and csi[axis].HasField("dim_value") else 0
        if fixed and fixed != have:
            raise ValueError(f"{field}: this generalist is for systems of {fixed} {what} "
                             f"(a network of fixed size), the system has {have}")


def _fix_dims(value, dims: list[int]) -> None:
    """Set every dim after the batch axis of an ONNX ValueInfo to ``dims``."""
    shape = value.type.tensor_type.shape.dim
    if len(shape) != len(dims) + 1:
        raise ValueError(f"generalist: {value.name} has rank {len(shape)}, expected "
                         f"{len(dims) + 1}")
    for axis, size in enumerate(dims, start=1):
        shape[axis].Clear()
        shape[axis].dim_value = size


def baked_id(generalist_id: str, spec) -> str:
    """Default id of a baked model: ``<generalist>-n{N}-m{M}-<8 hex of the spec>``."""
    digest = hashlib.sha256(spec.to_json().encode()).hexdigest()[:8]
    return f"{generalist_id}-n{spec.n_sensors}-m{spec.n_channels}-{digest}"


def baked_card(generalist_card: dict, spec, model_id: str, source: str) -> Card:
    """The card of ``generalist_card``'s actor baked for ``spec`` (no evaluation yet);
    ``source``: where the generalist came from (a folder, a checkpoint, the service)."""
    n, m = spec.n_sensors, spec.n_channels
    scenario, mapping = generalist_card["scenario"], generalist_card["mapping"]
    d = virtual_dim(scenario, n, m, mapping)
    return Card(
        id=model_id, scenario=scenario, mapping=mapping,
        policy=generalist_card.get("policy", "ppo"), recipe="generalist",
        actor=generalist_card.get("actor"),
        baked_from={"generalist": generalist_card["id"],
                    "training": (generalist_card.get("training") or {}).get("systems"),
                    "version": generalist_card.get("version"), "source": source},
        n_sensors=n, n_channels=m, virtual_dim=d,
        inputs={"aoi": ["batch", n], "csi": ["batch", n, m]}, outputs={"action": ["batch", d]},
        system=spec.model_dump(mode="json"), onnx=generalist_card.get("onnx"),
        version=generalist_card.get("version"), format=generalist_card.get("format"))

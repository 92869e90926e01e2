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

import contextlib
import fcntl
import hashlib
import json
import os
import re
import shutil
import tempfile
import time
from pathlib import Path

from core.features import CONSTANTS, feature_constants
from core.files import atomic_write_bytes
from core.mapping import virtual_dim

GENERALIST_INPUTS = ("aoi", "csi", *CONSTANTS)
KIND = "generalist"


def bake(generalist: bytes, spec, scenario: int, mapping: str, costs=None) -> bytes:
    """The ONNX bytes of ``generalist`` (a generalist graph) baked for ``spec``.

    Parameters
    ----------
    generalist : a serialised generalist graph (inputs :data:`GENERALIST_INPUTS`).
    spec : core.spec.SystemSpec of the target system (N sensors, M channels).
    scenario, mapping : the generalist's, fixing the output width D.
    costs : optional core.plant.CostTable of ``spec``.

    Returns the serialised model: inputs ``aoi`` [batch, N], ``csi`` [batch, N, M], output
    ``action`` [batch, D]; raises ValueError if ``generalist`` is not a generalist graph.
    """
    import onnx
    from onnx import numpy_helper
    model = onnx.load_from_string(generalist)
    graph = model.graph
    names = tuple(i.name for i in graph.input)
    if sorted(names) != sorted(GENERALIST_INPUTS):
        raise ValueError(f"generalist: graph inputs are {list(names)}, expected "
                         f"{list(GENERALIST_INPUTS)}")
    n, m = spec.n_sensors, spec.n_channels
    values = feature_constants(spec, costs)
    keep = [i for i in graph.input if i.name in ("aoi", "csi")]
    del graph.input[:]
    graph.input.extend(keep)
    for value in graph.input:  # the copies that extend() made
        _fix_dims(value, [n] if value.name == "aoi" else [n, m])
    for out in graph.output:
        _fix_dims(out, [virtual_dim(scenario, n, m, mapping)])
    graph.initializer.extend(numpy_helper.from_array(values[name], name) for name in CONSTANTS)
    del graph.value_info[:]  # symbolic shapes of the generalist; onnxruntime infers them anew
    return model.SerializeToString()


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


def baked_card(generalist_card: dict, spec, model_id: str) -> dict:
    """The card of ``generalist_card``'s actor baked for ``spec`` (no evaluation yet)."""
    n, m = spec.n_sensors, spec.n_channels
    scenario, mapping = generalist_card["scenario"], generalist_card["mapping"]
    d = virtual_dim(scenario, n, m, mapping)
    return {
        "id": model_id, "scenario": scenario, "mapping": mapping, "policy": "ppo",
        "recipe": "generalist", "actor": generalist_card.get("actor"),
        "baked_from": {"generalist": generalist_card["id"],
                       "training": generalist_card.get("training", {}).get("systems"),
                       "version": generalist_card.get("version")},
        "n_sensors": n, "n_channels": m, "virtual_dim": d,
        "inputs": {"aoi": ["batch", n], "csi": ["batch", n, m]},
        "outputs": {"action": ["batch", d]},
        "system": spec.model_dump(mode="json"),
        "onnx": generalist_card.get("onnx"), "version": generalist_card.get("version"),
        "format": generalist_card.get("format"),
    }


#: A model id: letters, digits, '.', '_', '-', starting with a letter or digit, at most 128.
MODEL_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")
#: Path words of the service's routes under /v1/models/ (``reload``): an id named so could
#: never be addressed.
ROUTE_WORDS = frozenset({"reload"})
#: Names Windows reserves for devices, with any extension: such a folder cannot be copied to
#: (or from) a Windows machine.
_RESERVED = re.compile(r"^(con|prn|aux|nul|com[0-9]|lpt[0-9])(\..*)?$", re.IGNORECASE)


def check_model_id(model_id: str) -> str:
    """``model_id`` if it can name a model folder everywhere, else ValueError saying why."""
    if not isinstance(model_id, str) or not MODEL_ID.match(model_id):
        raise ValueError("must be 1-128 letters, digits, '.', '_' or '-', starting with a "
                         "letter or digit")
    if model_id.lower() in ROUTE_WORDS:
        raise ValueError(f"{model_id!r} is a route of the service (/v1/models/{model_id})")
    if _RESERVED.match(model_id):
        raise ValueError(f"{model_id!r} is a device name on Windows (CON, PRN, AUX, NUL, "
                         "COM0-9, LPT0-9, with any extension)")
    if model_id.endswith("."):
        raise ValueError("must not end with '.' (Windows drops it: the folder would change "
                         "name)")
    return model_id


def is_baked(card: dict) -> bool:
    """Whether a card is that of a baked model (written by a bake, which may delete it)."""
    return isinstance(card, dict) and "baked_from" in card


class TooManyModels(Exception):
    """The models folder holds ``limit`` baked models already."""

    def __init__(self, limit: int):
        super().__init__(f"the models folder holds {limit} baked models already (the limit)")
        self.limit = limit


@contextlib.contextmanager
def models_lock(models_dir: str | os.PathLike):
    """An exclusive lock on the models folder, between threads and processes alike (an flock
    on the folder itself, so nothing is added to it): every create, replace or remove of a
    model folder holds it, which makes "exists? then rename" atomic for all writers."""
    fd = os.open(models_dir, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


#: Prefixes of the hidden folders of a write, a replace and a remove in progress (the
#: registry skips names starting with '.'); :func:`remove_leftovers` clears those that a
#: process which died mid-way left behind.
STAGING, REPLACED, DELETED = ".staging.", ".replaced.", ".deleted."


def staging_folder(models_dir: str | os.PathLike, model_id: str) -> Path:
    """A new hidden folder in ``models_dir`` to write a model into before :func:`publish`."""
    root = Path(models_dir)
    root.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(dir=root, prefix=f"{STAGING}{model_id}."))


def remove_leftovers(models_dir: str | os.PathLike, older_than_s: float) -> list[str]:
    """Remove the hidden folders of writes, replaces and removes that have not changed for
    ``older_than_s`` seconds (no live writer takes that long); returns their names."""
    root = Path(models_dir)
    if not root.is_dir():
        return []
    now, gone = time.time(), []
    for entry in root.iterdir():
        if entry.name.startswith((STAGING, REPLACED, DELETED)) and entry.is_dir():
            if now - entry.stat().st_mtime > older_than_s:
                shutil.rmtree(entry, ignore_errors=True)
                gone.append(entry.name)
    return gone


def publish(staged: Path, model_id: str, *, replace: bool = False,
            max_baked: int | None = None) -> Path:
    """Rename the written folder ``staged`` to ``<its parent>/<model_id>``, atomically.

    ``FileExistsError`` if that model exists and not ``replace``; :class:`TooManyModels` if
    ``staged`` is baked and ``max_baked`` baked models exist already. ``staged`` is removed
    on any failure.
    """
    root = staged.parent
    folder = root / check_model_id(model_id)
    try:
        os.chmod(staged, 0o755)  # mkdtemp makes 0700
        with models_lock(root):
            exists = folder.exists()
            if exists and not replace:
                raise FileExistsError(f"model {model_id!r} already exists")
            if max_baked is not None and not exists and is_baked(_card_of(staged)):
                if sum(is_baked(_card_of(f)) for f in root.iterdir()
                       if f.is_dir() and not f.name.startswith(".")) >= max_baked:
                    raise TooManyModels(max_baked)
            if exists:
                old = Path(tempfile.mkdtemp(dir=root, prefix=f"{REPLACED}{model_id}."))
                os.replace(folder, old / model_id)
                os.replace(staged, folder)
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.rename(staged, folder)
    except BaseException:
        shutil.rmtree(staged, ignore_errors=True)
        raise
    return folder


def write_model(models_dir: str | os.PathLike, model_id: str, actor: bytes, card_json: bytes,
                replace: bool = False) -> Path:
    """Write ``models_dir/<model_id>/`` whole or not at all; returns the folder.

    Both files go into a :func:`staging_folder`, then :func:`publish` renames it into place;
    ``FileExistsError`` if the model exists and not ``replace``.
    """
    check_model_id(model_id)
    tmp = staging_folder(models_dir, model_id)
    try:
        atomic_write_bytes(tmp / "actor.onnx", actor)
        atomic_write_bytes(tmp / "card.json", card_json)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return publish(tmp, model_id, replace=replace)


def remove_model(models_dir: str | os.PathLike, model_id: str) -> None:
    """Remove ``models_dir/<model_id>/`` at once: renamed away under :func:`models_lock`,
    then deleted (``FileNotFoundError`` if it does not exist)."""
    root = Path(models_dir)
    folder = root / check_model_id(model_id)
    with models_lock(root):
        if not folder.is_dir():
            raise FileNotFoundError(f"model {model_id!r} does not exist")
        gone = Path(tempfile.mkdtemp(dir=root, prefix=f"{DELETED}{model_id}."))
        os.replace(folder, gone / model_id)
    shutil.rmtree(gone, ignore_errors=True)


def _card_of(folder: Path) -> dict:
    try:
        return json.loads((folder / "card.json").read_bytes())
    except (OSError, ValueError):
        return {}

"""The artifacts in ``models/`` (DESIGN, "The artifacts in models/"): one home for their
contract, shared by every writer (``training.export``, ``core.bake``, the service's bakes) and
every reader (``service.registry``, ``training.report``).

A model folder ``models/<id>/`` holds ``actor.onnx`` and ``card.json``. Here: the card's
schema (:class:`Card`, :class:`GeneralistCard`), the ONNX input/output contract
(:func:`check_actor_io`), the one way to open a session (:func:`open_session`), the ids a
folder may have (:func:`check_model_id`), and the atomic folder operations (:func:`write_model`,
:func:`publish`, :func:`remove_model`), made atomic between every writer by :func:`models_lock`.

onnxruntime is imported where it is used: core's own dependencies are numpy and scipy.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import re
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from core.files import atomic_write_bytes
from core.mapping import MAPPINGS

CARD_FILE, ACTOR_FILE = "card.json", "actor.onnx"
KIND = "generalist"  # the card's "kind" of a generalist artifact


class _CardFile(BaseModel):
    """A ``card.json``: extra keys are kept (a card is also a record of how the model was
    made)."""

    model_config = ConfigDict(extra="allow")

    def to_json(self) -> bytes:
        """The card file's bytes (indented, as shipped)."""
        return (self.model_dump_json(indent=2, exclude_none=True) + "\n").encode()


class Optimum(BaseModel):
    """A small system's card's ``optimum`` (``core.optimal.card_optimum``): the exact average
    cost of the optimum, of the greedy and of the actor through its mapping, on the MDP with
    AoI capped at ``aoi_cap`` and power levels ``p_max / 2^k``, k < ``levels``."""

    model_config = ConfigDict(extra="allow")

    aoi_cap: int = Field(ge=2)
    levels: int = Field(ge=1)
    optimal: float = Field(gt=0)
    greedy: float = Field(gt=0)
    actor: float = Field(gt=0)
    greedy_ratio: float = Field(gt=0)
    actor_ratio: float = Field(gt=0)


class Card(_CardFile):
    """``card.json`` of a servable model: what every writer fills and every reader checks."""

    id: str
    scenario: Literal[1, 2, 3]
    mapping: Literal[MAPPINGS]
    policy: str | None = Field(None, description="how the actor was made: 'ppo', 'dqn', ...")
    recipe: str | None = None
    n_sensors: int = Field(ge=1)
    n_channels: int = Field(ge=1)
    virtual_dim: int = Field(ge=1)
    system: dict[str, Any]
    inputs: dict[str, list] | None = None
    outputs: dict[str, list] | None = None
    training: dict[str, Any] | None = None
    baked_from: dict[str, Any] | None = None
    evaluation: dict[str, Any] | None = None
    optimum: Optimum | None = Field(None, description="small systems: the exact optimum, the "
                                    "greedy's and the actor's exact costs (core.optimal)")
    onnx: dict[str, Any] | None = None
    version: Any = None
    format: Any = None


class GeneralistCard(_CardFile):
    """``card.json`` of a generalist (``models/generalist-sS``): baked, never served itself."""

    id: str
    kind: Literal["generalist"]
    scenario: Literal[1, 2, 3]
    mapping: Literal["assign", "pack", "choice", "value"]
    policy: str | None = None
    training: dict[str, Any] | None = None
    version: Any = None


def is_baked(card: dict) -> bool:
    """Whether a card is that of a baked model (written by a bake, which may delete it)."""
    return isinstance(card, dict) and "baked_from" in card


def open_session(model, intra_op_threads: int = 1, inter_op_threads: int = 1):
    """An onnxruntime CPU session of ``model`` (a path or the serialised bytes), sequential,
    all graph optimisations, errors only in the log."""
    import onnxruntime as ort
    options = ort.SessionOptions()
    options.intra_op_num_threads = intra_op_threads
    options.inter_op_num_threads = inter_op_threads
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.log_severity_level = 3
    source = model if isinstance(model, bytes) else str(model)
    return ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])


def check_actor_io(session, n_sensors: int, n_channels: int, virtual_dim: int | None,
                   symbolic_batch: bool = False) -> None:
    """The contract of a per-system ``actor.onnx``: inputs ``aoi`` [batch, N] and ``csi``
    [batch, N, M], output ``action`` [batch, D] (``virtual_dim``; None: any D), all float32;
    the batch axis symbolic where ``symbolic_batch`` (an export's promise), else any size.
    ValueError naming what differs."""
    inputs = {i.name: i for i in session.get_inputs()}
    if set(inputs) != {"aoi", "csi"}:
        raise ValueError(f"inputs must be 'aoi' and 'csi', got {sorted(inputs)}")
    for name, want in (("aoi", ["batch", n_sensors]), ("csi", ["batch", n_sensors, n_channels])):
        _check_arg(inputs[name], want, "input", symbolic_batch)
    outputs = {o.name: o for o in session.get_outputs()}
    if "action" not in outputs:
        raise ValueError(f"no output named 'action' (outputs: {sorted(outputs)})")
    _check_arg(outputs["action"], ["batch", virtual_dim or "D"], "output", symbolic_batch)


def _check_arg(arg, want: list, kind: str, symbolic_batch: bool) -> None:
    """An ONNX input/output: float32, rank and fixed dims as ``want`` (str = any size)."""
    if symbolic_batch and not isinstance(arg.shape[0] if arg.shape else None, str):
        raise ValueError(f"{kind} {arg.name!r}: the batch axis must be symbolic, got "
                         f"{arg.shape}")
    if arg.type != "tensor(float)":
        raise ValueError(f"{kind} {arg.name!r} must be float32, got {arg.type}")
    shape = arg.shape
    if len(shape) != len(want):
        raise ValueError(f"{kind} {arg.name!r} has rank {len(shape)} ({shape}), expected "
                         f"{len(want)} ({want})")
    for axis, (have, expect) in enumerate(zip(shape, want)):
        if isinstance(expect, int) and isinstance(have, int) and have != expect:
            raise ValueError(f"{kind} {arg.name!r} has shape {shape}, expected {want} (axis "
                             f"{axis}: {have} != {expect})")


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
        atomic_write_bytes(tmp / ACTOR_FILE, actor)
        atomic_write_bytes(tmp / CARD_FILE, card_json)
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
        return json.loads((folder / CARD_FILE).read_bytes())
    except (OSError, ValueError):
        return {}

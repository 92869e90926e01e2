"""The model registry: every ``models/<id>/`` folder loaded once into an immutable object.

A :class:`Registry` is never modified: a reload builds a new one and swaps the reference on
``app.state`` in one assignment, so a request (which takes the reference once, through the
``get_registry`` dependency) sees either the old registry or the new one, never a mix.

A folder whose card or actor is missing, corrupt or inconsistent is skipped with a logged
reason and listed as unavailable; the others are served. Model ids come from folder names and
requests are matched against the registry's dict: a request's id never reaches the file system.

Everything that does not depend on the request is prepared at load: the onnxruntime session
(one thread by default), the cost table ``J_n(tau)``, the baseline policies, the stability
report and the JSON of the GET routes. A request then costs one ``session.run``, one
``core.mapping`` call, one ``core.access`` decoding and a table lookup.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import onnxruntime as ort
import orjson
from pydantic import ValidationError

from core.artifact import (ACTOR_FILE, CARD_FILE, KIND, Card, GeneralistCard, check_actor_io,
                           check_model_id, is_baked, open_session)
from core.bake import generalist_constants
from core.decision import Decider, Decision, NonFiniteAction, UnavailablePolicy
from core.mapping import check_scenario, virtual_dim
from core.spec import SystemSpec, error_summary
from core.stability import stability_report
from service.errors import ApiError, short
from service.schemas import errors_of
from service.settings import Settings

log = logging.getLogger("service.registry")



class ModelLoadError(Exception):
    """Why a model folder cannot be served (shown in /v1/models and the log)."""


@dataclass(frozen=True)
class Generalist:
    """A generalist artifact (``models/generalist-sS``): not served, baked by POST /v1/models."""

    id: str
    card: dict
    scenario: int
    mapping: str
    graph: bytes  # the serialised generalist ONNX graph (core.bake's input)

    @classmethod
    def load(cls, folder: Path, card: dict, settings: Settings) -> Generalist:
        try:
            valid = GeneralistCard.model_validate(card)
        except ValidationError as err:
            first = errors_of(err)[0]
            raise ModelLoadError(f"{CARD_FILE}: {first['field']}: {first['message']}") from None
        if valid.id != folder.name:
            raise ModelLoadError(f"{CARD_FILE}: id {short(valid.id)} does not match the folder "
                                 f"name {folder.name!r}")
        session = _open_session(folder / ACTOR_FILE, settings)
        try:
            generalist_constants([i.name for i in session.get_inputs()])
        except ValueError as exc:
            raise ModelLoadError(f"{ACTOR_FILE}: {exc}") from None
        return cls(folder.name, card, valid.scenario, valid.mapping,
                   (folder / ACTOR_FILE).read_bytes())

    def summary(self) -> dict:
        return {"id": self.id, "scenario": self.scenario, "mapping": self.mapping,
                "systems": self.card.get("training", {}).get("systems"),
                "version": self.card.get("version")}


class LoadedModel(Decider):
    """One servable model: its card, spec, onnxruntime session and precomputed tables; its
    decisions are :class:`core.decision.Decider`'s, with errors as HTTP errors."""

    def __init__(self, folder: Path, settings: Settings, card: dict | None = None):
        self.id = folder.name
        self.card_dict = _read_card(folder) if card is None else card
        self.card = _valid_card(self.card_dict)
        self.spec = _read_spec(self.card_dict["system"])
        self.scenario, self.mapping = self.card.scenario, self.card.mapping
        self.n_sensors, self.n_channels = self.spec.n_sensors, self.spec.n_channels
        self.virtual_dim = self.card.virtual_dim
        self._check_card()
        # The cost table J[n, tau] grows itself thread-safely, and the routes have it grown in
        # a worker thread before an inline lookup would need it (see service.app._serve).
        super().__init__(_open_session(folder / ACTOR_FILE, settings), self.spec,
                         self.scenario, self.mapping)
        self._check_actor()
        try:
            self.stability, self.stability_error = stability_report(self.spec), None
        except Exception as exc:  # e.g. too many channel states: the model is still servable
            self.stability, self.stability_error = None, f"{type(exc).__name__}: {exc}"
        self.detail_json = orjson.dumps({
            "id": self.id, "card": self.card_dict,
            "stability": None if self.stability is None else self.stability.model_dump(),
            "stability_error": self.stability_error})

    # -- loading checks ------------------------------------------------------------------
    def _check_card(self) -> None:
        card = self.card
        if card.id != self.id:
            raise ModelLoadError(f"{CARD_FILE}: id {short(card.id)} does not match the folder "
                                 f"name {self.id!r}")
        try:
            check_scenario(card.scenario, card.mapping)
        except ValueError as exc:
            raise ModelLoadError(f"{CARD_FILE}: {exc}") from None
        for key, value in (("n_sensors", self.n_sensors), ("n_channels", self.n_channels)):
            if getattr(card, key) != value:
                raise ModelLoadError(f"{CARD_FILE}: {key} = {getattr(card, key)} but the "
                                     f"system has {value}")
        want = virtual_dim(card.scenario, self.n_sensors, self.n_channels, card.mapping)
        if card.virtual_dim != want:
            raise ModelLoadError(f"{CARD_FILE}: virtual_dim = {card.virtual_dim}, expected "
                                 f"{want} for scenario {card.scenario} ({card.mapping}) at "
                                 f"N = {self.n_sensors}, M = {self.n_channels}")

    def _check_actor(self) -> None:
        n, m, d = self.n_sensors, self.n_channels, self.virtual_dim
        try:
            check_actor_io(self.session, n, m, d)
        except ValueError as exc:
            raise ModelLoadError(f"{ACTOR_FILE}: {exc}") from None
        # A dry run on a batch of 2 catches what symbolic shapes hide (a wrong output size, a
        # batch axis that is not one) and warms the session up.
        level = float(np.median(self.spec.gain_levels_array))
        aoi = np.ones((2, n), dtype=np.int64)
        csi = np.full((2, n, m), level)
        try:
            action = self.actor_action(aoi, csi)
        except Exception as exc:
            raise ModelLoadError(f"{ACTOR_FILE}: a test run failed: {exc}") from None
        if action.shape != (2, d):
            raise ModelLoadError(f"{ACTOR_FILE}: output 'action' has shape {list(action.shape)} "
                                 f"for a batch of 2, expected [2, {d}] (virtual_dim)")
        if not np.all(np.isfinite(action)):
            raise ModelLoadError(f"{ACTOR_FILE}: non-finite actions on a test state")

    # -- requests ------------------------------------------------------------------------
    def state_arrays(self, aoi: list, csi: list, batch: bool) -> tuple[np.ndarray, np.ndarray]:
        """Validated request lists -> aoi (B, N) int64 and csi (B, N, M) float64.

        The element types and ranges are already checked (pydantic); here the shapes are, and
        a mismatch names the first offending field, e.g. ``csi[2]: expected M = 5 gains``.
        """
        n, m = self.n_sensors, self.n_channels
        if batch and not aoi:
            raise ApiError(422, "aoi", "must hold at least one state")
        lead = (len(aoi),) if batch else ()
        try:
            a = np.array(aoi, dtype=np.int64)
            c = np.array(csi, dtype=np.float64)
        except ValueError:  # ragged
            a = c = None
        if a is None or a.shape != (*lead, n) or c.shape != (*lead, n, m):
            self._shape_error(aoi, csi, batch)
        return (a, c) if batch else (a[None], c[None])

    def _shape_error(self, aoi, csi, batch: bool):
        if batch:
            if len(csi) != len(aoi):
                raise ApiError(422, "csi", f"expected {len(aoi)} states (as many as aoi), got "
                                           f"{len(csi)}")
            for b, (a_b, c_b) in enumerate(zip(aoi, csi)):
                self._check_state(a_b, c_b, f"[{b}]")
        else:
            self._check_state(aoi, csi, "")
        raise ApiError(422, "body", "aoi and csi have inconsistent shapes")  # pragma: no cover

    def _check_state(self, aoi, csi, at: str) -> None:
        n, m = self.n_sensors, self.n_channels
        if len(aoi) != n:
            raise ApiError(422, f"aoi{at}", f"expected N = {n} entries (one per sensor of "
                                            f"model {self.id!r}), got {len(aoi)}")
        if len(csi) != n:
            raise ApiError(422, f"csi{at}", f"expected N = {n} rows (one per sensor of model "
                                            f"{self.id!r}), got {len(csi)}")
        for i, row in enumerate(csi):
            if len(row) != m:
                raise ApiError(422, f"csi{at}[{i}]", f"expected M = {m} gains (one per channel "
                                                     f"of model {self.id!r}), got {len(row)}")

    def decide(self, aoi: np.ndarray, csi: np.ndarray, slot, policy: str,
               **split) -> Decision:
        """:meth:`core.decision.Decider.decide` (``split``: its ``parts`` and ``map_fn``); an
        unavailable baseline is a 422 naming the ``policy`` field, a non-finite action a 500
        (the model's fault, not the client's)."""
        try:
            return super().decide(aoi, csi, slot, policy, **split)
        except UnavailablePolicy as exc:
            raise ApiError(422, "policy", f"{policy!r} is not available for model "
                                          f"{self.id!r}: {exc}") from None
        except NonFiniteAction as exc:
            raise ApiError(500, "model", f"the actor of {self.id!r}: {exc}") from None

    def summary(self) -> dict:
        return {"id": self.id, "available": True, "reason": None, "scenario": self.scenario,
                "mapping": self.mapping, "trained_by": self.card.policy,
                "n_sensors": self.n_sensors, "n_channels": self.n_channels,
                "virtual_dim": self.virtual_dim, "baselines": sorted(self.baselines),
                "version": self.card.version}


def _read_card(folder: Path) -> dict:
    path = folder / CARD_FILE
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ModelLoadError(f"{CARD_FILE}: missing") from None
    except OSError as exc:
        raise ModelLoadError(f"{CARD_FILE}: unreadable ({exc.strerror})") from None
    try:
        card = orjson.loads(raw)
    except orjson.JSONDecodeError as exc:
        raise ModelLoadError(f"{CARD_FILE}: not valid JSON ({exc})") from None
    if not isinstance(card, dict):
        raise ModelLoadError(f"{CARD_FILE}: expected a JSON object")
    return card


def _valid_card(card: dict) -> Card:
    try:
        return Card.model_validate(card)
    except ValidationError as err:
        first = errors_of(err)[0]
        raise ModelLoadError(f"{CARD_FILE}: {first['field']}: {first['message']}") from None


def _read_spec(system: dict) -> SystemSpec:
    try:
        return SystemSpec.model_validate(system)
    except ValidationError as err:
        raise ModelLoadError(f"{CARD_FILE}: system.{error_summary(err)}") from None


def _open_session(path: Path, settings: Settings) -> ort.InferenceSession:
    if not path.is_file():
        raise ModelLoadError(f"{ACTOR_FILE}: missing")
    try:
        return open_session(path, settings.intra_op_threads, settings.inter_op_threads)
    except Exception as exc:
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        text = text.replace(str(path), ACTOR_FILE)  # reasons are public: no server paths
        raise ModelLoadError(f"{ACTOR_FILE}: onnxruntime cannot load it ({text[:300]})") from None


@dataclass(frozen=True)
class Registry:
    """Immutable: the loaded models and the reasons for the skipped folders."""

    models: dict[str, LoadedModel]
    unavailable: dict[str, str]
    models_dir: Path
    generalists: dict[str, Generalist] = field(default_factory=dict)
    #: Why the last load of a folder failed, where its last good version is still served.
    reload_errors: dict[str, str] = field(default_factory=dict)
    list_json: bytes = field(repr=False, default=b"")  # GET /v1/models, prepared once
    #: :func:`scan` of the folder as loaded: a folder whose entry is unchanged is not reloaded.
    fingerprints: dict[str, tuple] = field(repr=False, default_factory=dict)

    @classmethod
    def build(cls, models: dict[str, LoadedModel], unavailable: dict[str, str],
              models_dir: Path, generalists: dict[str, Generalist] | None = None,
              reload_errors: dict[str, str] | None = None,
              fingerprints: dict[str, tuple] | None = None) -> Registry:
        generalists, reload_errors = generalists or {}, reload_errors or {}
        rows = [{**m.summary(), "reload_error": reload_errors.get(m.id)}
                for m in models.values()]
        rows += [{"id": k, "available": False, "reason": v, "baselines": []}
                 for k, v in unavailable.items()]
        rows.sort(key=lambda r: r["id"])
        listing = {"models": rows, "generalists": [
            {**g.summary(), "reload_error": reload_errors.get(k)}
            for k, g in sorted(generalists.items())]}
        return cls(models, unavailable, models_dir, generalists, reload_errors,
                   orjson.dumps(listing), fingerprints or {})

    def changed(self) -> bool:
        """Whether the models folder differs from what this registry loaded (a few stat calls
        per folder: cheap enough to poll)."""
        return scan(self.models_dir) != self.fingerprints

    def baked(self, model_id: str) -> bool:
        """Whether ``model_id`` is a served model that a bake wrote."""
        model = self.models.get(model_id)
        return model is not None and is_baked(model.card_dict)

    def n_baked(self) -> int:
        return sum(is_baked(m.card_dict) for m in self.models.values())

    def generalist(self, generalist_id: str) -> Generalist:
        """The generalist ``generalist_id``, or a 404 naming the ``generalist`` field."""
        found = self.generalists.get(generalist_id)
        if found is None:
            listed = ", ".join(sorted(self.generalists)) or "none"
            raise ApiError(404, "generalist", f"unknown generalist {short(generalist_id)} "
                                              f"(available: {listed})")
        return found

    def get(self, model_id: str) -> LoadedModel:
        """The model ``model_id``, or a 404 naming the ``model_id`` field."""
        model = self.models.get(model_id)
        if model is not None:
            return model
        if model_id in self.generalists:
            raise ApiError(404, "model_id", f"{model_id!r} is a generalist, not served itself: "
                                            "bake it for a system with POST /v1/models")
        if model_id in self.unavailable:
            raise ApiError(404, "model_id", f"model {model_id!r} is unavailable: "
                                            f"{self.unavailable[model_id]}")
        known = sorted(self.models)
        listed = ", ".join(known[:20]) + (", ..." if len(known) > 20 else "")
        raise ApiError(404, "model_id", f"unknown model {short(model_id)} (available: "
                                        f"{listed or 'none'})")


def load_registry(settings: Settings, previous: Registry | None = None) -> Registry:
    """Load every model folder under ``settings.models_dir`` (skipping bad ones, logged).

    A folder that fails to load but was served by ``previous`` (a reload) keeps its last good
    version, with the failure in ``reload_errors``: a half-copied or corrupted update must not
    take a working model out of service.
    """
    root = Path(settings.models_dir)
    models, unavailable, generalists, reload_errors = {}, {}, {}, {}
    if not root.is_dir():
        log.warning("models folder %s does not exist: serving no models", root)
    fingerprints = scan(root)
    for name, print_ in fingerprints.items():
        if previous is not None and previous.fingerprints.get(name) == print_:
            _keep(previous, name, models, generalists, unavailable, reload_errors)
            continue
        folder = root / name
        start = time.perf_counter()
        try:
            try:
                check_model_id(folder.name)
            except ValueError as exc:
                raise ModelLoadError(f"folder name is not a valid model id: {exc}") from None
            card = _read_card(folder)
            if card.get("kind") == KIND:
                generalists[folder.name] = Generalist.load(folder, card, settings)
                log.info("generalist %s loaded", folder.name)
                continue
            model = LoadedModel(folder, settings, card)
        except Exception as exc:  # one broken folder must never stop the others
            if isinstance(exc, ModelLoadError):
                reason = str(exc)
            else:
                reason = f"unexpected error: {type(exc).__name__}: {exc}"
                log.exception("model %s: unexpected error", folder.name)
            kept = _last_good(previous, folder.name, models, generalists)
            if kept:
                reload_errors[folder.name] = reason
                log.warning("model %s: reload failed, still serving its last good version: "
                            "%s", folder.name, reason)
            else:
                unavailable[folder.name] = reason
                log.warning("model %s skipped: %s", folder.name, reason)
            continue
        models[model.id] = model
        log.info("model %s loaded (scenario %d, N = %d, M = %d) in %.0f ms", model.id,
                 model.scenario, model.n_sensors, model.n_channels,
                 1e3 * (time.perf_counter() - start))
    return Registry.build(models, unavailable, root, generalists, reload_errors, fingerprints)


def scan(root: Path) -> dict[str, tuple]:
    """Every model folder of ``root`` (names not starting with '.' or '_'), sorted, with what
    changes when it or its files are replaced: (inode, mtime, size) of each."""
    try:
        entries = sorted(os.scandir(root), key=lambda e: e.name)
    except OSError:
        return {}
    out = {}
    for entry in entries:
        if entry.name.startswith((".", "_")) or not entry.is_dir():
            continue
        out[entry.name] = tuple(_stat_key(os.path.join(entry.path, name))
                                for name in ("", CARD_FILE, ACTOR_FILE))
    return out


def _stat_key(path: str) -> tuple | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_ino, st.st_mtime_ns, st.st_size


def _keep(previous: Registry, name: str, models: dict, generalists: dict, unavailable: dict,
          reload_errors: dict) -> None:
    """Carry ``previous``'s entry of the unchanged folder ``name`` over as it was."""
    for old, new in ((previous.models, models), (previous.generalists, generalists),
                     (previous.unavailable, unavailable), (previous.reload_errors,
                                                           reload_errors)):
        if name in old:
            new[name] = old[name]


def _last_good(previous: Registry | None, name: str, models: dict, generalists: dict) -> bool:
    """Put ``previous``'s model or generalist ``name`` into ``models``/``generalists``."""
    if previous is None:
        return False
    for old, new in ((previous.models, models), (previous.generalists, generalists)):
        if name in old:
            new[name] = old[name]
            return True
    return False

"""Shared machinery of the learners: observation normalisation, MLPs, checkpoints, logs, systems.

Everything an algorithm needs that is not the algorithm itself lives here (the SB3 habit), so
:mod:`training.ppo` and :mod:`training.dqn` stay thin and read top to bottom.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import os
from pathlib import Path

import numpy as np
import torch
from torch import nn

from core.files import atomic_write_bytes
from core.spec import TRANSITION_GAIN_LEVELS, SystemSpec, generate

#: Bumped when the checkpoint or card layout changes.
FORMAT_VERSION = 1


# ------------------------------------------------------------------------------ sizes


def k_factor(n_sensors: int, n_channels: int) -> float:
    """K = sqrt(N / M) log2(M + 1), the paper's width factor (Section V-A)."""
    return math.sqrt(n_sensors / n_channels) * math.log2(n_channels + 1)


def hidden_sizes(n_sensors: int, n_channels: int, multipliers=(70, 50, 30)) -> list[int]:
    """Hidden layer widths ceil(70 K), ceil(50 K), ceil(30 K)."""
    k = k_factor(n_sensors, n_channels)
    return [math.ceil(m * k) for m in multipliers]


def paper_episodes(n_sensors: int, n_channels: int) -> int:
    """Table II: E = ceil(250 N/M sqrt(N M)) episodes."""
    return math.ceil(250 * n_sensors / n_channels * math.sqrt(n_sensors * n_channels))


def model_id(scenario: int, n_sensors: int, n_channels: int, mapping: str = "proposed",
             recipe: str = "ours", hard: bool = False) -> str:
    """DESIGN's ids: ``s3-n10-m5`` (the project's recipe), ``paper-s3-n10-m5`` (the paper's),
    ``s2naive-n10-m5`` (the paper's naive benchmark), ``hard-`` first on transition channels."""
    tag = f"s{scenario}" + ("naive" if mapping == "naive" else "")
    if recipe == "paper" and mapping != "naive":
        tag = f"paper-{tag}"
    return f"{'hard-' if hard else ''}{tag}-n{n_sensors}-m{n_channels}"


def generalist_id(scenario: int) -> str:
    """DESIGN's id of a generalist checkpoint for baking: ``generalist-s{S}``."""
    return f"generalist-s{scenario}"


def is_hard(spec) -> bool:
    """Whether ``spec`` is on the ``transition`` channel family."""
    levels, hard = spec.gain_levels_array, np.asarray(TRANSITION_GAIN_LEVELS)
    return levels.shape == hard.shape and bool(np.allclose(levels, hard))


# ---------------------------------------------------------------------- normalisation


OBS_NORMS = ("none", "log")


class ObsNorm(nn.Module):
    """Raw (AoI, CSI) -> network input features; part of every network (and of the ONNX graph).

    Parameters
    ----------
    n_sensors, n_channels : int
    mode : "none" or "log"
        ``"none"`` feeds the raw state as the paper does: ``[tau, g]`` (gains ~1e-8..1e-1).
        ``"log"`` feeds ``tau / aoi_scale`` (clipped at ``aoi_clip / aoi_scale``) and the
        standardised ``log10 g``, centred and scaled by the spec's gain levels so that the
        levels span roughly [-1.5, 1.5].
    gain_levels : (H,) power gains of the spec (sets the log centre and scale).
    aoi_scale, aoi_clip : float

    ``forward(aoi (B, N), csi (B, N, M)) -> (B, N + N M)`` float32, sensor-major like the env.
    """

    def __init__(self, n_sensors: int, n_channels: int, mode: str = "log", gain_levels=None,
                 aoi_scale: float = 10.0, aoi_clip: float = 100.0):
        super().__init__()
        if mode not in OBS_NORMS:
            raise ValueError(f"obs_norm: must be one of {OBS_NORMS}, got {mode!r}")
        self.n_sensors, self.n_channels, self.mode = n_sensors, n_channels, mode
        logs = np.log10(np.asarray(gain_levels if gain_levels is not None else [1e-8, 1e-1]))
        centre = float((logs.max() + logs.min()) / 2)
        half = float(max((logs.max() - logs.min()) / 2, 1.0)) / 1.5
        self.register_buffer("log_centre", torch.tensor(centre, dtype=torch.float32))
        self.register_buffer("log_scale", torch.tensor(half, dtype=torch.float32))
        self.aoi_scale, self.aoi_clip = float(aoi_scale), float(aoi_clip)

    @property
    def in_dim(self) -> int:
        return self.n_sensors * (self.n_channels + 1)

    def forward(self, aoi: torch.Tensor, csi: torch.Tensor) -> torch.Tensor:
        flat = csi.reshape(csi.shape[0], self.n_sensors * self.n_channels)
        if self.mode == "none":
            return torch.cat([aoi, flat], dim=-1)
        a = torch.clamp(aoi, max=self.aoi_clip) / self.aoi_scale
        g = (torch.log10(torch.clamp(flat, min=1e-30)) - self.log_centre) / self.log_scale
        return torch.cat([a, g], dim=-1)


def split_obs(obs: torch.Tensor, n_sensors: int, n_channels: int):
    """Env observation (B, N + N M) -> aoi (B, N), csi (B, N, M) tensors (see core.env)."""
    return obs[:, :n_sensors], obs[:, n_sensors:].reshape(-1, n_sensors, n_channels)


def mlp(in_dim: int, hidden: list[int], out_dim: int, out_gain: float = 1.0) -> nn.Sequential:
    """Fully connected ReLU network; orthogonal init (CleanRL), ``out_gain`` on the last layer."""
    layers, d = [], in_dim
    for h in hidden:
        layers += [_init(nn.Linear(d, h), math.sqrt(2)), nn.ReLU()]
        d = h
    layers.append(_init(nn.Linear(d, out_dim), out_gain))
    return nn.Sequential(*layers)


def _init(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


# ----------------------------------------------------------------------------- files


def atomic_write_json(path: str | os.PathLike, obj) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2) + "\n").encode())


def save_checkpoint(path: str | os.PathLike, state: dict) -> None:
    """torch.save ``state`` atomically (a killed run never leaves a torn checkpoint)."""
    buf = io.BytesIO()
    torch.save(state, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_checkpoint(path: str | os.PathLike) -> dict:
    return torch.load(path, map_location="cpu", weights_only=False)


class MetricsLog:
    """Append-only JSONL, one record per update; ``truncate(offset)`` rolls back on resume."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def offset(self) -> int:
        return self.path.stat().st_size if self.path.exists() else 0

    def truncate(self, offset: int) -> None:
        if self.path.exists():
            with open(self.path, "r+b") as f:
                f.truncate(offset)

    def write(self, record: dict) -> None:
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()


def read_jsonl(path: str | os.PathLike) -> list[dict]:
    with open(path, encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]


# ---------------------------------------------------------------------------- systems


def load_or_generate(system: str | None, n_sensors: int, n_channels: int,
                     system_seed: int = 0) -> SystemSpec:
    """The spec in ``system`` (a JSON path) or ``core.spec.generate(N, M, system_seed)``."""
    if system:
        spec = SystemSpec.load(system)
        if (spec.n_sensors, spec.n_channels) != (n_sensors, n_channels):
            raise ValueError(f"--system: {system} has N={spec.n_sensors}, M={spec.n_channels}, "
                             f"but --sensors {n_sensors} --channels {n_channels} were given")
        return spec
    return generate(n_sensors, n_channels, seed=system_seed)


def transform_reward(cost: np.ndarray, mode: str, floor: float) -> np.ndarray:
    """Training reward from the (positive) sum cost ``cost`` (any shape), by ``mode``:
    ``"none"`` minus the cost, ``"floor"`` in units of the floor ``sum_n J_n(1)``, ``"log"``
    minus the log of the cost over the floor (at most 0)."""
    if mode == "none":
        return -cost
    if mode == "floor":
        return -cost / floor
    return -np.log(np.maximum(cost / floor, 1.0))


def load_run(checkpoint_path, algo: str, config_cls):
    """(checkpoint dict, its config, its system spec) of a checkpoint of ``algo``; ValueError
    if it is another algorithm's."""
    ckpt = load_checkpoint(checkpoint_path)
    if ckpt.get("algo") != algo:
        raise ValueError(f"{checkpoint_path}: not a {algo.upper()} checkpoint "
                         f"(algo={ckpt.get('algo')!r})")
    return ckpt, config_cls.from_dict(ckpt["config"]), SystemSpec.from_json(ckpt["system"])


def rollout_seed(seed: int, update: int, num_envs: int) -> int:
    """Env seed of rollout ``update``: env rows get ``seed_row = this + i`` (core.env), so
    disjoint blocks of ``num_envs`` per update keep every episode's streams distinct, and a
    resumed run re-creates exactly the same episodes without pickling the simulator."""
    return int(seed) * 1_000_003 + 7919 + update * num_envs


def set_torch_threads(n: int = 1) -> None:
    """One intra-op thread: the machine is shared and small MLPs gain nothing from more."""
    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(n)
    except RuntimeError:  # already set in this process
        pass


def open_run(out_dir, algo: str, cfg, spec: SystemSpec, resume: bool):
    """The run folder of a training run: ``(out, checkpoint path, log, checkpoint, cfg, spec)``.

    On resume (and a checkpoint exists) the config and spec come from the checkpoint;
    otherwise the config is finalised and ``config.json``, ``system.json`` and a fresh
    ``metrics.jsonl`` are written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path = out / "checkpoint.pt"
    log = MetricsLog(out / "metrics.jsonl")
    ckpt = None
    if resume and ckpt_path.exists():
        ckpt = load_checkpoint(ckpt_path)
        cfg = type(cfg).from_dict(ckpt["config"])
        spec = SystemSpec.from_json(ckpt["system"])
    else:
        cfg.finalize()
        log.truncate(0)
        atomic_write_json(out / "config.json", {"algo": algo, **cfg.to_dict()})
        spec.save(out / "system.json")
    return out, ckpt_path, log, ckpt, cfg, spec


@dataclasses.dataclass
class ConfigDict:
    """The base of the learners' hyperparameter dataclasses (each with a ``finalize()``): the
    recipe that composed the run (``training.recipes``), nested sections (fields whose default
    is a dataclass: ``cfg.selection.eval_every``), ``build``, ``to_dict`` and ``from_dict``."""

    recipe: str = "paper"
    """The recipe of ``training.recipes`` the run was composed from ("ours", "paper", "dqn");
    it names the exported model (``model_id``) and is written on its card."""

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def sections(cls) -> dict:
        """The nested configs: field name -> its dataclass."""
        return {f.name: f.default_factory for f in dataclasses.fields(cls)
                if dataclasses.is_dataclass(f.default_factory)}

    @classmethod
    def path(cls, key: str) -> tuple:
        """``(section or None, field)`` of ``key``: a top-level field, a section's field by its
        dotted name ("cloning.bc_rounds") or by its own name alone ("bc_rounds": every field
        name is unique across the sections). KeyError if it names none."""
        sections = cls.sections()
        top = {f.name for f in dataclasses.fields(cls)} - set(sections)
        section, dot, name = key.rpartition(".")
        if dot:
            if section in sections and name in _names(sections[section]):
                return section, name
        elif key in top:
            return None, key
        else:
            for section, section_cls in sections.items():
                if key in _names(section_cls):
                    return section, key
        raise KeyError(key)

    @classmethod
    def build(cls, strict: bool = True, **values):
        """The config of ``values``: top-level fields, a section as a dataclass or a dict, and
        a section's fields by flat or dotted name (:meth:`path`). This is also the migration of
        the flat form that configs had before the sections (``bc_rounds`` rather than
        ``cloning.bc_rounds``). ``strict=False`` ignores unknown keys."""
        sections = cls.sections()
        top, nested = {}, {name: {} for name in sections}
        for key, value in values.items():
            if key in sections:
                nested[key].update(dataclasses.asdict(value) if dataclasses.is_dataclass(value)
                                   else value)
                continue
            try:
                section, name = cls.path(key)
            except KeyError:
                if strict:
                    raise TypeError(f"{cls.__name__}: unknown field {key!r}") from None
                continue
            if section is None:
                top[name] = value
            else:
                nested[section][name] = value
        for name, section_cls in sections.items():
            known = _names(section_cls)
            top[name] = section_cls(**{k: v for k, v in nested[name].items()
                                       if strict or k in known})
        return cls(**top)

    def get(self, key: str):
        """The value of a field by flat or dotted name (:meth:`path`)."""
        section, name = self.path(key)
        return getattr(getattr(self, section) if section else self, name)

    @classmethod
    def from_dict(cls, d: dict):
        """Rebuild (and finalise) from ``to_dict`` output, nested or in the flat form saved
        before the sections (:meth:`build`); unknown keys are ignored. A config saved before
        ``recipe`` was a field gets the one its fields make (no actor field: the DQN's; the
        paper's flat MLP from scratch: "paper"; else "ours")."""
        if "recipe" not in d:
            expert = d.get("expert", (d.get("cloning") or {}).get("expert", "none"))
            paper = d.get("actor", "mlp") == "mlp" and expert == "none"
            names = {f.name for f in dataclasses.fields(cls)}
            d = {**d, "recipe": "dqn" if "actor" not in names else "paper" if paper else "ours"}
        return cls.build(strict=False, **d).finalize()


def _names(section_cls) -> set:
    return {f.name for f in dataclasses.fields(section_cls)}


@dataclasses.dataclass
class SelectionConfig:
    """Model selection (``training.runner.Selection``, SB3's EvalCallback habit; a deviation:
    the paper ships the last actor). Nested as ``cfg.selection``."""

    eval_every: int = 25
    """Every this many updates the deterministic policy is evaluated for eval_slots slots on
    fixed seeds (CRN); the best weights are kept in the checkpoint and are what export ships.
    0 = off (ship the last)."""
    eval_slots: int = 500
    """Slots per env of the periodic deterministic evaluation."""
    eval_envs: int = 4
    """Envs of the periodic deterministic evaluation."""
    confirm_slots: int = 2000
    """After a start phase (the expert start), when the run ends, the selected weights are
    evaluated against the start for this many slots per env on another seed, and the start is
    kept unless the selected ones are better there too (a selection on eval_slots can be
    noise)."""


@dataclasses.dataclass
class BaseConfig(ConfigDict):
    """The fields every learner shares (PPO's and the DQN's configs extend it): the system,
    the seed, the episodes, the network's widths, the observation and reward scaling, the
    checkpoint cadence, the threads, and model selection."""

    scenario: int = 3
    """Multiple-access scheme: 1 (OMA), 2 (NOMA + SIC per channel), 3 (NOMA + IRC + SIC)."""
    n_sensors: int = 10
    """N, the number of sensors (plants)."""
    n_channels: int = 5
    """M, the number of frequency channels."""
    seed: int = 0
    """Seeds torch (init, action noise, minibatches, exploration) and every rollout's env
    streams."""
    episodes: int = 0
    """E, training episodes of T slots; 0 = Table II's ceil(250 N/M sqrt(N M))."""
    episode_length: int = 128
    """T, slots per episode (= rollout length per env)."""
    num_envs: int = 8
    """Deviation (paper: 1): parallel envs per rollout; E/num_envs updates, same gradient
    steps per sample. Only wall time changes (fewer, batched forward passes)."""
    gamma: float = 0.95
    """Discount factor beta."""
    minibatch_size: int = 128
    """Minibatch size B."""
    max_grad_norm: float = 1.0
    """Gradient-norm threshold (each network's gradient clipped to this global norm)."""
    hidden_multipliers: tuple[int, int, int] = (70, 50, 30)
    """Hidden widths are ceil(c K) for these c."""
    obs_norm: str = "log"
    """Deviation (paper: "none", raw state): "log" feeds tau/aoi_scale and standardised
    log10 gains; it is a layer of the network, so it is inside the exported ONNX graph."""
    aoi_scale: float = 10.0
    """AoI divisor of the "log" observation normalisation."""
    reward_scale: str = "floor"
    """Deviation (paper: "none", r = -sum MSE): "floor" divides the cost by the floor
    sum_n J_n(1) (same optimum, O(1) values); "log" uses -log(cost / floor) (changes the
    objective; kept as an option for the measurements in the README)."""
    checkpoint_every: int = 25
    """Updates between atomic checkpoints (and always at the end)."""
    torch_threads: int = 1
    """torch intra-op threads (the machine is shared; small MLPs)."""
    selection: SelectionConfig = dataclasses.field(default_factory=SelectionConfig)
    """Model selection (:class:`SelectionConfig`)."""

    # derived (filled by finalize) ------------------------------------------------------
    hidden: tuple[int, ...] = dataclasses.field(default=(), metadata={"derived": True})
    """Hidden layer widths."""
    num_updates: int = dataclasses.field(default=0, metadata={"derived": True})
    """ceil(episodes / num_envs)."""

    def finalize_base(self) -> None:
        """Fill the shared derived fields (each learner's ``finalize`` calls it)."""
        if self.episodes <= 0:
            self.episodes = paper_episodes(self.n_sensors, self.n_channels)
        self.hidden_multipliers = tuple(self.hidden_multipliers)
        self.hidden = tuple(hidden_sizes(self.n_sensors, self.n_channels, self.hidden_multipliers))
        self.num_updates = math.ceil(self.episodes / self.num_envs)

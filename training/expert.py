"""Expert start: behaviour cloning and DAgger from a model-based policy.

The expert (:func:`make_expert`: a ``core.policies`` baseline, or the lookahead teacher of
``core.teacher``, which makes this expert iteration) labels states with its real allocation,
which is turned into the virtual action of the actor's mapping by the mapping's exact inverse
(``core.mapping.to_virtual``), and the actor's mean is regressed on it (:func:`loss_weights`).
Round 0 visits the states of the expert's own rollouts; every later round (DAgger) visits the
states of the current actor's deterministic rollouts, labels them with the expert, adds them
to the data set and refits, so the actor learns to recover from its own mistakes.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from core.env import RemoteEstimationVectorEnv, split_observation
from core.mapping import to_virtual
from core.policies import BASELINES, make_policy

@dataclass
class CloningConfig:
    """The expert start: behaviour cloning with DAgger (:func:`clone`) and the teacher's
    options. Nested as ``cfg.cloning`` (``PPOConfig``)."""

    expert: str = "none"
    """"none" (the paper: PPO from scratch) or a core.policies baseline ("greedy") or
    "teacher" (core.teacher, Scenarios 2 and 3: expert iteration) cloned with DAgger before
    PPO."""
    teacher_rollout_slots: int = 0
    """expert "teacher": slots of greedy rollouts after each candidate (0: the one-slot best)."""
    teacher_rollouts: int = 8
    """expert "teacher": rollouts per shortlisted candidate (common random numbers)."""
    teacher_keep: int = 8
    """expert "teacher": candidates passed from the one-slot cost to the rollouts."""
    bc_rounds: int = 4
    """Behaviour-cloning rounds: round 0 on the expert's states, then DAgger rounds."""
    bc_envs: int = 32
    """Envs per cloning round."""
    bc_steps: int = 64
    """Slots per env per cloning round."""
    bc_grad_steps: int = 400
    """Adam steps per cloning round, on all states so far."""
    bc_batch: int = 128
    """Cloning minibatch size."""
    bc_lr: float = 1e-3
    """Cloning learning rate."""
    bc_priority_weight: float = 1.0
    """Mapping "pack": weight of the priorities' squared errors in the cloning loss (the
    others' is 1; :func:`loss_weights`). Above 1 where the expert reorders the packing, as the
    teacher does."""
    bc_priority_loss: str = "l2"
    """Mapping "pack": "l2" (squared error) or "l1" (absolute error) on the priorities. The
    teacher raises one sensor above the rest where its search finds that better; where the
    state does not tell which sensor, a squared error learns the mean, a small raise of every
    sensor, which scrambles the greedy's order; an absolute error learns the median, no raise
    unless one is likely, and keeps the order."""
    bc_power_weight: float = 1.0
    """Mapping "pack": weight of the power caps' squared errors in the cloning loss. Above 1
    where a cap short of ``core.mapping.POWER_REACH`` must not lower a full-power sensor's
    levels."""


#: What ``cfg.cloning.expert`` may name: a baseline of ``core.policies`` or the lookahead teacher.
EXPERTS = (*BASELINES, "teacher")


def make_expert(cfg, spec, costs=None):
    """The expert ``cfg.cloning.expert`` for ``spec``: a ``core.policies`` baseline, or
    ``core.teacher.Teacher`` with ``cfg.teacher_*`` options (imported here, not in
    ``core.policies``: the teacher is built on the greedy). Either has ``urgency(aoi)``, the
    weights :func:`expert_targets` inverts the ``pack`` mapping with."""
    if cfg.cloning.expert == "teacher":
        from core.teacher import Teacher
        return Teacher(spec, cfg.scenario, rollout_slots=cfg.cloning.teacher_rollout_slots,
                       rollouts=cfg.cloning.teacher_rollouts, keep=cfg.cloning.teacher_keep,
                       seed=cfg.seed, costs=costs)
    return make_policy(cfg.cloning.expert, spec, cfg.scenario, costs)


def expert_targets(expert, scenario: int, mapping: str, spec, aoi, csi,
                   allocation=None) -> np.ndarray:
    """(B, D) virtual actions that map back to the expert's allocation of each state
    (``allocation``, when the caller already has it)."""
    allocation = expert(aoi, csi) if allocation is None else allocation
    return to_virtual(scenario, allocation, spec.n_sensors, spec.n_channels, spec.radio.p_max_w,
                      mapping, weight=expert.urgency(aoi), csi=csi, radio=spec.radio)


def loss_weights(cfg, n_sensors: int, n_channels: int) -> torch.Tensor:
    """(D,) weights of the cloning loss per virtual dim: ``cfg.cloning.bc_priority_weight`` on
    the ``pack`` mapping's priorities, ``bc_power_weight`` on its power caps, 1 elsewhere. A
    priority acts as ``exp(PRIORITY_SCALE a)``: an error of 0.01 in it is a factor e in a
    weight, where a mask score tolerates errors of tenths, so an unweighted squared error
    hardly sees the priorities; a cap below ``POWER_REACH`` lowers every level of a
    full-power sensor."""
    if cfg.mapping != "pack":
        return torch.ones(())
    weight = torch.ones(n_sensors, n_channels + 2)
    weight[:, 0] = cfg.cloning.bc_priority_weight
    weight[:, 1] = cfg.cloning.bc_power_weight
    return weight.reshape(-1)


def absolute_error_dims(cfg, n_sensors: int, n_channels: int) -> torch.Tensor:
    """(D,) bool: the virtual dims whose cloning loss is the absolute error (the ``pack``
    priorities with ``bc_priority_loss = "l1"``), the squared error elsewhere."""
    if cfg.mapping != "pack" or cfg.cloning.bc_priority_loss == "l2":
        return torch.zeros((), dtype=torch.bool)
    dims = torch.zeros(n_sensors, n_channels + 2, dtype=torch.bool)
    dims[:, 0] = True
    return dims.reshape(-1)


def clone(actor, spec, cfg, seed: int, deadline: float = float("inf"), log=None,
          progress: bool = False) -> dict:
    """Behaviour-clone ``cfg.cloning.expert`` into ``actor`` (in place) with
    ``cfg.cloning.bc_rounds`` rounds.

    Parameters
    ----------
    actor : a training.ppo / training.actors actor (``mean(aoi, csi)``, ``parameters()``).
    spec : core.spec.SystemSpec; cfg : training.ppo.PPOConfig (the ``bc_*`` fields).
    seed : seeds the rollouts and the minibatches.
    deadline : ``time.perf_counter()`` value after which no new round starts.
    log : optional callable(record dict), one record per round.
    progress : show a tqdm bar over the rounds (with the time they will take).

    Returns
    -------
    dict: ``rounds``, ``states``, ``loss`` (last round's mean squared error), ``wall_s``.
    """
    t0 = time.perf_counter()
    n, m = spec.n_sensors, spec.n_channels
    expert = make_expert(cfg, spec)
    env = RemoteEstimationVectorEnv(spec, cfg.scenario, num_envs=cfg.cloning.bc_envs,
                                    mapping=cfg.mapping,
                                    episode_length=cfg.episode_length)
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(actor.parameters(), lr=cfg.cloning.bc_lr)
    dim_weight = loss_weights(cfg, n, m)
    absolute = absolute_error_dims(cfg, n, m)
    states_aoi, states_csi, targets = [], [], []
    done, loss = 0, float("nan")
    rounds = range(cfg.cloning.bc_rounds)
    if progress:
        from tqdm import tqdm
        rounds = tqdm(rounds, unit="round", dynamic_ncols=True,
                      desc=f"expert start ({cfg.cloning.expert})")
    for round_ in rounds:
        if time.perf_counter() > deadline:
            break
        obs, _ = env.reset(seed=seed * 7919 + round_ * cfg.cloning.bc_envs)
        for _ in range(cfg.cloning.bc_steps):
            aoi, csi = split_observation(obs, n, m)
            states_aoi.append(aoi.astype(np.float32))
            states_csi.append(csi.astype(np.float32))
            allocation = expert(aoi, csi)
            targets.append(expert_targets(expert, cfg.scenario, cfg.mapping, spec, aoi, csi,
                                          allocation))
            if round_ == 0:
                obs, *_ = env.step_allocation(allocation)
            else:
                with torch.no_grad():
                    action = actor.mean(torch.from_numpy(states_aoi[-1]),
                                        torch.from_numpy(states_csi[-1])).numpy()
                obs, *_ = env.step(action)
        x_aoi = torch.from_numpy(np.concatenate(states_aoi))
        x_csi = torch.from_numpy(np.concatenate(states_csi))
        y = torch.as_tensor(np.concatenate(targets), dtype=torch.float32)
        losses = []
        for _ in range(cfg.cloning.bc_grad_steps):
            idx = torch.randint(0, y.shape[0], (cfg.cloning.bc_batch,), generator=gen)
            diff = actor.mean(x_aoi[idx], x_csi[idx]) - y[idx]
            err = (dim_weight * torch.where(absolute, diff.abs(), diff ** 2)).mean()
            opt.zero_grad()
            err.backward()
            opt.step()
            losses.append(err.item())
        loss = float(np.mean(losses[-max(1, len(losses) // 10):]))
        done = round_ + 1
        if progress:
            rounds.set_postfix(loss=f"{loss:.4f}", states=int(y.shape[0]))
        if log is not None:
            log({"bc_round": done, "bc_states": int(y.shape[0]), "bc_loss": loss,
                 "bc_s": round(time.perf_counter() - t0, 2)})
    return {"rounds": done, "states": sum(len(a) for a in states_aoi), "loss": loss,
            "wall_s": time.perf_counter() - t0}

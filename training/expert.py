"""Expert start: behaviour cloning and DAgger from a model-based policy.

The expert (:func:`make_expert`: a ``core.policies`` baseline, the lookahead teacher of
``core.teacher``, which makes this expert iteration, or the exact optimum of ``core.optimal``
where the system is small enough) labels states with its real allocation,
which is turned into the virtual action of the actor's mapping by the mapping's exact inverse
(``core.mapping.to_virtual``), and the actor's mean is regressed on it (:func:`loss_weights`).
The ``choice`` mapping has no inverse: its expert is ``core.teacher.ChoiceTeacher``, which
labels the sensors whose visit-first plan is best, and the actor's scores are fitted as the
logits of a choice (:func:`choice_loss`).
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
from core.features import feature_constants
from core.mapping import PRIORITY_SCALE, to_virtual
from core.policies import BASELINES, make_policy

@dataclass
class CloningConfig:
    """The expert start: behaviour cloning with DAgger (:func:`clone`) and the teacher's
    options. Nested as ``cfg.cloning`` (``PPOConfig``)."""

    expert: str = "none"
    """"none" (the paper: PPO from scratch) or a core.policies baseline ("greedy") or
    "teacher" (core.teacher, Scenarios 2 and 3: expert iteration) or "optimum" (core.optimal's
    exact optimum where the system is small enough, ``optimum_states``; the teacher
    elsewhere) or "choice" (core.teacher.ChoiceTeacher, the expert of mapping "choice" and
    only of it) cloned with DAgger before PPO. An actor cloned from the optimum of the system
    it is evaluated on is its teacher, not a learning result: "optimum" is for generalists,
    whose training systems are never those they are evaluated on."""
    teacher_rollout_slots: int = 0
    """expert "teacher": slots of greedy rollouts after each candidate (0: the one-slot best)."""
    teacher_rollouts: int = 8
    """expert "teacher": rollouts per shortlisted candidate (common random numbers)."""
    teacher_keep: int = 8
    """expert "teacher": candidates passed from the one-slot cost to the rollouts."""
    teacher_enumerate: int = 0
    """expert "teacher": every plan of the greedy's action set is a candidate where it has at
    most this many ((1 + M L)^N; 0: never), the neighbourhood otherwise."""
    optimum_states: int = 100_000
    """expert "optimum": the largest capped MDP (K^N x H^(NM) states) solved exactly."""
    optimum_aoi_cap: int = 30
    """expert "optimum": K, the AoI cap of the exact solve (AoI above it read as K)."""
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
    bc_lr_end: float = 1.0
    """The learning rate of the last cloning step, as a fraction of ``bc_lr``: decayed
    linearly over every round's steps (1: constant). Adam's steps at a constant rate leave
    the priorities a noise the ``pack`` mapping amplifies (``loss_weights``)."""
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


#: What ``cfg.cloning.expert`` may name: a baseline of ``core.policies``, the lookahead teacher,
#: the exact optimum or the choice teacher.
EXPERTS = (*BASELINES, "teacher", "optimum", "choice")


class Optimum:
    """The exact optimum of a ``core.optimal.CappedMDP`` (its action table over the capped
    states: an AoI above the cap reads as the cap) as an expert: ``(aoi, csi) -> Allocation``,
    with the greedy's ``urgency(aoi)`` to explain its plans to the ``pack`` inverse."""

    def __init__(self, mdp, solution=None):
        solution = mdp.solve() if solution is None else solution
        self.cost = solution.cost
        self._policy = mdp.table_policy(solution.policy)
        self.urgency = make_policy("greedy", mdp.spec, mdp.scenario, mdp.costs).urgency

    def __call__(self, aoi, csi, slot=0):
        return self._policy(aoi, csi)


def make_expert(cfg, spec, costs=None):
    """The expert ``cfg.cloning.expert`` for ``spec``: a ``core.policies`` baseline,
    ``core.teacher.Teacher`` with ``cfg.teacher_*`` options (imported here, not in
    ``core.policies``: the teacher is built on the greedy), or :class:`Optimum` where the
    capped MDP has at most ``optimum_states`` states (the teacher elsewhere), or
    ``core.teacher.ChoiceTeacher`` (``expert=choice``, whose ``label`` the cloning reads). Each has
    ``urgency(aoi)``, the weights :func:`expert_targets` inverts the ``pack`` mapping with."""
    c = cfg.cloning
    if c.expert == "choice":
        from core.teacher import ChoiceTeacher
        return ChoiceTeacher(spec, cfg.scenario, costs)
    if c.expert == "optimum":
        from core.optimal import CappedMDP, capped_states
        if capped_states(spec, c.optimum_aoi_cap) <= c.optimum_states:
            return Optimum(CappedMDP(spec, cfg.scenario, c.optimum_aoi_cap, costs=costs))
    if c.expert in ("teacher", "optimum"):
        from core.teacher import Teacher
        return Teacher(spec, cfg.scenario, rollout_slots=c.teacher_rollout_slots,
                       rollouts=c.teacher_rollouts, keep=c.teacher_keep, seed=cfg.seed,
                       costs=costs, enumerate_up_to=c.teacher_enumerate)
    return make_policy(c.expert, spec, cfg.scenario, costs)


def expert_targets(expert, scenario: int, mapping: str, spec, aoi, csi,
                   allocation=None) -> np.ndarray:
    """(B, D) virtual actions that map back to the expert's allocation of each state
    (``allocation``, when the caller already has it)."""
    allocation = expert(aoi, csi) if allocation is None else allocation
    return to_virtual(scenario, allocation, spec.n_sensors, spec.n_channels, spec.radio.p_max_w,
                      mapping, weight=expert.urgency(aoi), csi=csi, radio=spec.radio)


def choice_loss(mean: torch.Tensor, best: torch.Tensor) -> torch.Tensor:
    """``-log P(a best choice)`` of the ``choice`` mapping's scores ``mean`` (B, N), read as
    logits ``PRIORITY_SCALE x mean`` (the log-urgency prior's units), against ``best`` (B, N)
    0/1: every choice of least one-slot cost is right (:meth:`ChoiceTeacher.label`)."""
    logits = PRIORITY_SCALE * mean
    right = torch.logsumexp(logits.masked_fill(best <= 0, -torch.inf), -1)
    return (torch.logsumexp(logits, -1) - right).mean()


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


def clone(actor, specs, cfg, seed: int, deadline: float = float("inf"), log=None,
          progress: bool = False, experts=None) -> dict:
    """Behaviour-clone ``cfg.cloning.expert`` into ``actor`` (in place) with
    ``cfg.cloning.bc_rounds`` rounds, on one system or on several pooled.

    Every round rolls out ``cfg.cloning.bc_envs`` envs of every system and labels their
    states; the Adam steps then take their minibatches from the systems in turn (step ``i``
    from system ``i mod K``), each with its own constants (``actor.mean``'s ``system``), so a
    generalist fits all of them at once instead of forgetting the earlier ones.

    Parameters
    ----------
    actor : a training.ppo / training.actors actor (``mean(aoi, csi)``, ``parameters()``);
        with more than one system a pair actor (``mean(aoi, csi, system)``).
    specs : sequence of core.spec.SystemSpec (K >= 1); cfg : training.ppo.PPOConfig (the
        ``bc_*`` fields).
    seed : seeds the rollouts and the minibatches.
    deadline : ``time.perf_counter()`` value after which no new round starts.
    log : optional callable(record dict), one record per round.
    progress : show a tqdm bar over the rounds (with the time they will take).
    experts : optional, one expert per system instead of :func:`make_expert`'s (a policy
        ``(aoi, csi) -> Allocation`` with ``urgency(aoi)``, e.g. ``core.optimal``'s optimum
        to see what the actor and its mapping can reproduce of a perfect teacher).

    Returns
    -------
    dict: ``rounds``, ``states`` (over all systems), ``loss`` (last round's mean weighted
    error), ``wall_s``.
    """
    t0 = time.perf_counter()
    c = cfg.cloning
    experts = [make_expert(cfg, spec) for spec in specs] if experts is None else experts
    if len(experts) != len(specs):
        raise ValueError(f"experts: one per system, got {len(experts)} for {len(specs)}")
    systems = [_ClonedSystem(actor, spec, cfg, len(specs) > 1, expert)
               for spec, expert in zip(specs, experts)]
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(actor.parameters(), lr=c.bc_lr)
    decay = torch.optim.lr_scheduler.LinearLR(opt, 1.0, c.bc_lr_end,
                                              max(1, c.bc_rounds * c.bc_grad_steps - 1))
    done, loss = 0, float("nan")
    rounds = range(c.bc_rounds)
    if progress:
        from tqdm import tqdm
        rounds = tqdm(rounds, unit="round", dynamic_ncols=True, desc=f"expert start ({c.expert})")
    for round_ in rounds:
        if time.perf_counter() > deadline:
            break
        for k, system in enumerate(systems):
            system.collect(seed * 7919 + round_ * c.bc_envs + k * 1_000_003, dagger=round_ > 0)
        data = [system.data() for system in systems]
        losses = []
        for step in range(c.bc_grad_steps):
            system, (x_aoi, x_csi, y) = systems[step % len(systems)], data[step % len(systems)]
            idx = torch.randint(0, y.shape[0], (c.bc_batch,), generator=gen)
            mean = system.mean(x_aoi[idx], x_csi[idx])
            if cfg.mapping == "choice":
                err = choice_loss(mean, y[idx])
            else:
                diff = mean - y[idx]
                err = (system.dim_weight * torch.where(system.absolute, diff.abs(),
                                                       diff ** 2)).mean()
            opt.zero_grad()
            err.backward()
            opt.step()
            decay.step()
            losses.append(err.item())
        loss = float(np.mean(losses[-max(1, len(losses) // 10):]))
        done = round_ + 1
        states = sum(system.states for system in systems)
        if progress:
            rounds.set_postfix(loss=f"{loss:.4f}", states=states)
        if log is not None:
            log({"bc_round": done, "bc_states": states, "bc_loss": loss,
                 "bc_lr": opt.param_groups[0]["lr"], "bc_s": round(time.perf_counter() - t0, 2)})
    return {"rounds": done, "states": sum(system.states for system in systems), "loss": loss,
            "wall_s": time.perf_counter() - t0}


class _ClonedSystem:
    """One system of :func:`clone`: its env, expert, loss weights and labelled states."""

    def __init__(self, actor, spec, cfg, pooled: bool, expert):
        n, m = spec.n_sensors, spec.n_channels
        self.spec, self.cfg, self.n, self.m = spec, cfg, n, m
        self.expert = expert
        self.env = RemoteEstimationVectorEnv(spec, cfg.scenario, num_envs=cfg.cloning.bc_envs,
                                             mapping=cfg.mapping,
                                             episode_length=cfg.episode_length)
        self.dim_weight = loss_weights(cfg, n, m)
        self.absolute = absolute_error_dims(cfg, n, m)
        if pooled:  # its own constants, whatever system the actor has loaded
            consts = feature_constants(spec)
            system = tuple(torch.from_numpy(consts[name]) for name in actor.features.names)
            self.mean = lambda aoi, csi: actor.mean(aoi, csi, system)
        else:
            self.mean = actor.mean
        self.aoi, self.csi, self.targets = [], [], []

    @property
    def states(self) -> int:
        return sum(len(a) for a in self.aoi)

    def collect(self, seed: int, dagger: bool) -> None:
        """One round's ``bc_steps`` slots: the expert's rollouts, or (``dagger``) the actor's
        deterministic ones; every state labelled by the expert."""
        cfg, n, m = self.cfg, self.n, self.m
        obs, _ = self.env.reset(seed=seed)
        for _ in range(cfg.cloning.bc_steps):
            aoi, csi = split_observation(obs, n, m)
            self.aoi.append(aoi.astype(np.float32))
            self.csi.append(csi.astype(np.float32))
            if cfg.mapping == "choice":  # the best choices are the targets
                allocation, best = self.expert.label(aoi, csi)
                self.targets.append(best)
            else:
                allocation = self.expert(aoi, csi)
                self.targets.append(expert_targets(self.expert, cfg.scenario, cfg.mapping,
                                                   self.spec, aoi, csi, allocation))
            if not dagger:
                obs, *_ = self.env.step_allocation(allocation)
                continue
            with torch.no_grad():
                action = self.mean(torch.from_numpy(self.aoi[-1]),
                                   torch.from_numpy(self.csi[-1])).numpy()
            obs, *_ = self.env.step(action)

    def data(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(aoi, csi, targets) of every state so far."""
        return (torch.from_numpy(np.concatenate(self.aoi)),
                torch.from_numpy(np.concatenate(self.csi)),
                torch.as_tensor(np.concatenate(self.targets), dtype=torch.float32))

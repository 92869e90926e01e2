"""PPO for radio-resource allocation (the paper's Algorithm 1, Table II), CleanRL single-file style.

The actor maps the state (AoI, CSI) to a Gaussian over the scenario's *virtual* action
(DESIGN, "Action mapping"): a tanh mean and a softplus standard deviation per virtual dim. The
env (``core.env.RemoteEstimationVectorEnv``) clamps and maps it to a real allocation. The
critic is a separate MLP with one output. Both have ReLU hidden layers of
ceil(70K), ceil(50K), ceil(30K), K = sqrt(N/M) log2(M+1).

One rollout = one episode of ``episode_length`` (T = 128) slots in each of ``num_envs`` envs;
every episode ends in a truncation (never a termination), where GAE bootstraps from V of the
pre-reset observation ``info["final_obs"]``. The paper's E episodes therefore take
ceil(E / num_envs) updates, and the number of gradient steps per sample is the paper's
(``update_epochs`` passes over minibatches of 128).

Deviations from the paper are fields of :class:`PPOConfig` with the paper's setting named in
the docstring; ``training/README.md`` says which were measured and why they are on.
"""

from __future__ import annotations

import math
import time
import warnings
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn
from torch.distributions import Normal

from core.env import RemoteEstimationVectorEnv, split_observation
from core.evaluate import evaluate_policy
from core.mapping import check_scenario, virtual_dim
from core.plant import CostTable
from core.policies import virtual_action_policy
from core.spec import SystemSpec
from training.actors import FlatFeatures, PairActor, PairCritic
from training.common import (BaseConfig, ObsNorm, load_run, mlp, rollout_seed, set_torch_threads,
                             split_obs, transform_reward)
from training.expert import EXPERTS, CloningConfig, clone, expert_targets, make_expert
from training.evaluate import torch_mean_fn
from training.runner import EVAL_SEED, Run
from training.runner import train as runner_train

REWARD_SCALES = ("none", "floor", "log")
ACTORS = ("mlp", "features", "pairs")
VALUE_TARGETS = ("gae", "td0")


@dataclass
class DrawConfig:
    """Generalist draws (``training.generalist``, with ``PPOConfig.generalist``): the ranges a
    fresh system is drawn from every update, and the start and validation systems. Nested as
    ``cfg.draws``."""

    sensors_range: tuple[int, int] = (6, 50)
    """N is drawn from this closed range (``sensors_scale``)."""
    sensors_scale: str = "linear"
    """"linear": N uniform over the range; "log": log N uniform (N = floor(exp(u)), u uniform
    on [log lo, log(hi + 1))), as many draws per doubling of N, so small systems, where the
    teacher's targets differ most from system to system, are not outnumbered."""
    channels_range: tuple[int, int] = (2, 25)
    """M = round(N / SCR), clipped to this closed range."""
    scr_range: tuple[float, float] = (1.5, 3.0)
    """The sensor-to-channel ratio N / M is drawn uniformly from this range."""
    families: tuple[str, ...] = ("paper", "transition")
    """Channel families (core.spec.GAIN_LEVEL_PRESETS), drawn uniformly."""
    bc_systems: int = 12
    """Systems cloned at the expert start, pooled: every cloning round labels states of each
    and the Adam steps take them in turn (``training.expert.clone``)."""
    val_systems: int = 4
    """Held-out drawn systems of the periodic evaluation, which is then the mean ratio of the
    actor's average sum MSE to the greedy's on them (same seeds)."""


@dataclass
class PPOConfig(BaseConfig):
    """Hyperparameters; defaults are Table II unless a docstring says "deviation". The shared
    fields (system, seed, episodes, widths, scaling, checkpoints, ``selection``) are
    :class:`training.common.BaseConfig`'s; the expert start is ``cloning``, the generalist's
    draws ``draws``."""

    mapping: str = "proposed"
    """Scenario-2 virtual action mapping: "proposed" (binary code) or "naive" (benchmark)."""
    gae_lambda: float = 0.95
    """GAE smoothing factor alpha."""
    clip_coef: float = 0.2
    """Clip factor omega."""
    ent_coef: float = 0.01
    """Entropy loss weight w."""
    actor_lr: float = 1e-4
    """Adam learning rate of the actor."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic."""
    update_epochs: int = 3
    """Epochs (passes over the rollout) per update."""
    entropy_per_dim: bool = True
    """Deviation (paper: not stated, the sum): the entropy bonus is the mean over the D virtual
    dims, which keeps ent_coef's effect independent of D (measured: training/README.md)."""
    norm_adv: bool = True
    """Deviation (paper: not stated): standardise advantages per minibatch (CleanRL)."""
    value_target: str = "gae"
    """Critic target: "gae" (lambda-return, CleanRL; deviation) or "td0" (the paper's
    R(t) = r(t) + beta V(s(t+1)))."""
    init_std: float = 0.15
    """Initial policy std (softplus bias at init; the paper does not say). Small, so that the
    deterministic (mean) policy schedules every sensor from the start (measured:
    training/README.md)."""
    actor: str = "mlp"
    """Network: "mlp" (the paper's flat MLP over the N(M+1) inputs, via obs_norm), "features"
    (the same flat MLP over training.actors' in-graph system features, an ablation) or "pairs"
    (training.actors: shared per-pair weights, pooled contexts, the same features)."""
    pair_hidden: int = 64
    """Width of the "pairs" networks."""
    next_slot_features: bool = False
    """"pairs" networks: also read the next slot's features (training.actors: each pair's
    success one slot on, given its level now; how fast each sensor's urgency grows), which
    a generalist needs to tell systems of different channel laws and plants apart."""
    init_from: str = ""
    """Warm start (recipe "ours"): a PPO checkpoint of a "pairs" actor, e.g. trained on a
    smaller system, whose weights (not its system's baked constants) initialise this actor
    before the expert start. The pair network has no N- or M-sized weight."""
    cloning: CloningConfig = field(default_factory=CloningConfig)
    """The expert start (:class:`training.expert.CloningConfig`)."""
    expert_coef: float = 0.0
    """Weight of a behaviour-cloning term ||mean - expert action||^2 in the PPO actor loss,
    on the rollout's states labelled by the expert (0 = off, pure PPO after the start)."""
    expert_decay: float = 0.99
    """expert_coef is multiplied by this after every update."""
    critic_warmup: int = 10
    """After an expert start, updates that fit only the critic (the actor is held), so the
    first policy gradients use a critic of the expert's values rather than of noise."""
    reward_clip: float = 1e4
    """Rewards are clipped at -reward_clip (in floor units): a diverging rollout's costs
    (up to inf) keep the losses finite. Every clipped rollout is counted and reported."""
    max_logratio: float = 20.0
    """Not in the paper: log pi_new / pi_old is capped here before exp. Over hundreds of action
    dims one step can move it past 700, where the ratio is inf and the clipped surrogate's
    gradient NaN, which poisons the actor for good (the paper recipe, Scenario 3 at (51,17),
    in its first update). Below the cap nothing changes."""
    generalist: bool = False
    """Train one "pairs" actor across systems (training.generalist): every update draws a
    fresh generated system from ``draws``; n_sensors, n_channels are then those of the run's
    reference system (the first validation system)."""
    draws: DrawConfig = field(default_factory=DrawConfig)
    """The generalist's draws (:class:`DrawConfig`)."""

    # derived (filled by finalize) ------------------------------------------------------
    action_dim: int = field(default=0, metadata={"derived": True})
    """D, the virtual action size (core.mapping.virtual_dim)."""

    def finalize(self) -> "PPOConfig":
        """Validate and fill the derived fields, in one place."""
        expert = self.cloning.expert
        if self.reward_scale not in REWARD_SCALES:
            raise ValueError(f"reward_scale: must be one of {REWARD_SCALES}")
        if self.value_target not in VALUE_TARGETS:
            raise ValueError(f"value_target: must be one of {VALUE_TARGETS}")
        if self.actor not in ACTORS:
            raise ValueError(f"actor: must be one of {ACTORS}, got {self.actor!r}")
        if expert not in ("none", *EXPERTS):
            raise ValueError(f"expert: must be 'none' or one of {EXPERTS}, got {expert!r}")
        if expert in ("teacher", "optimum") and self.scenario == 1:
            raise ValueError(f"expert: {expert!r} (the teacher where the optimum is too large) "
                             "searches SIC plans, scenarios 2 and 3 only")
        if (expert == "choice") != (self.mapping == "choice") and expert != "none":
            raise ValueError("expert: 'choice' labels the 'choice' mapping's choices, and that "
                             f"mapping is cloned from it alone (got expert {expert!r}, mapping "
                             f"{self.mapping!r})")
        if self.mapping == "value":
            raise ValueError("mapping: 'value' is learned by training.value (an after-state "
                             "critic), not by PPO")
        if self.mapping == "choice" and self.expert_coef:
            raise ValueError("expert_coef: the 'choice' mapping has no inverse to regress on")
        if self.cloning.bc_priority_loss not in ("l1", "l2"):
            raise ValueError("bc_priority_loss: must be 'l1' or 'l2', got "
                             f"{self.cloning.bc_priority_loss!r}")
        if not 0.0 <= self.cloning.bc_lr_end <= 1.0:
            raise ValueError(f"bc_lr_end: must be in [0, 1], got {self.cloning.bc_lr_end!r}")
        check_scenario(self.scenario, self.mapping)
        if self.next_slot_features and self.actor != "pairs":
            raise ValueError("next_slot_features: only the 'pairs' networks read them")
        if self.generalist and (self.actor != "pairs"
                                or self.mapping not in ("assign", "pack", "choice")):
            raise ValueError("generalist: needs actor 'pairs' and mapping 'assign', 'pack' or "
                             "'choice' (no weight of theirs depends on N or M)")
        if self.draws.sensors_scale not in ("linear", "log"):
            raise ValueError("sensors_scale: must be 'linear' or 'log', got "
                             f"{self.draws.sensors_scale!r}")
        for name in ("sensors_range", "channels_range", "scr_range", "families"):
            setattr(self.draws, name, tuple(getattr(self.draws, name)))
        self.finalize_base()
        self.action_dim = virtual_dim(self.scenario, self.n_sensors, self.n_channels, self.mapping)
        return self



# ---------------------------------------------------------------------------- networks


class Actor(nn.Module):
    """(AoI, CSI) -> mean (tanh) and std (softplus) of the virtual action, (B, D) each."""

    def __init__(self, cfg: PPOConfig, gain_levels, norm: nn.Module | None = None):
        super().__init__()
        self.norm = norm if norm is not None else ObsNorm(
            cfg.n_sensors, cfg.n_channels, cfg.obs_norm, gain_levels, cfg.aoi_scale)
        *body, _ = mlp(self.norm.in_dim, list(cfg.hidden), 1)  # hidden layers + ReLUs
        self.body = nn.Sequential(*body)
        self.mean_head = nn.Linear(cfg.hidden[-1], cfg.action_dim)
        self.std_head = nn.Linear(cfg.hidden[-1], cfg.action_dim)
        for head in (self.mean_head, self.std_head):
            nn.init.orthogonal_(head.weight, 0.01)
        nn.init.zeros_(self.mean_head.bias)
        nn.init.constant_(self.std_head.bias, math.log(math.expm1(cfg.init_std)))

    def forward(self, aoi: torch.Tensor, csi: torch.Tensor):
        h = self.body(self.norm(aoi, csi))
        return torch.tanh(self.mean_head(h)), nn.functional.softplus(self.std_head(h)) + 1e-5

    def mean(self, aoi: torch.Tensor, csi: torch.Tensor) -> torch.Tensor:
        """The deterministic deployment action (maximum likelihood: the mean)."""
        return torch.tanh(self.mean_head(self.body(self.norm(aoi, csi))))


def make_actor(cfg: PPOConfig, spec: SystemSpec) -> nn.Module:
    """The actor of ``cfg.actor`` for ``spec``."""
    if cfg.actor == "pairs":
        return PairActor(spec, cfg.scenario, cfg.mapping, cfg.pair_hidden, cfg.init_std,
                         next_slot=cfg.next_slot_features)
    norm = FlatFeatures(spec) if cfg.actor == "features" else None
    return Actor(cfg, spec.gain_levels_array, norm)


def make_critic(cfg: PPOConfig, spec: SystemSpec) -> nn.Module:
    """The critic of ``cfg.actor`` for ``spec``."""
    if cfg.actor == "pairs":
        return PairCritic(spec, cfg.pair_hidden, next_slot=cfg.next_slot_features)
    norm = FlatFeatures(spec) if cfg.actor == "features" else None
    return Critic(cfg, spec.gain_levels_array, norm)


class Critic(nn.Module):
    """(AoI, CSI) -> V(s), shape (B,)."""

    def __init__(self, cfg: PPOConfig, gain_levels, norm: nn.Module | None = None):
        super().__init__()
        self.norm = norm if norm is not None else ObsNorm(
            cfg.n_sensors, cfg.n_channels, cfg.obs_norm, gain_levels, cfg.aoi_scale)
        self.net = mlp(self.norm.in_dim, list(cfg.hidden), 1, out_gain=1.0)

    def forward(self, aoi: torch.Tensor, csi: torch.Tensor) -> torch.Tensor:
        return self.net(self.norm(aoi, csi)).squeeze(-1)


# ------------------------------------------------------------------------------- GAE


def clipped_surrogate(logratio: torch.Tensor, adv: torch.Tensor, clip_coef: float,
                      max_logratio: float = math.inf):
    """PPO's clipped policy loss over a minibatch, with log pi_new / pi_old capped at
    ``max_logratio`` first (``PPOConfig.max_logratio``); returns (loss, ratio, capped logratio)."""
    logratio = logratio.clamp(max=max_logratio)
    ratio = logratio.exp()
    loss = torch.max(-adv * ratio, -adv * torch.clamp(ratio, 1 - clip_coef, 1 + clip_coef))
    return loss.mean(), ratio, logratio


def gae(rewards, values, next_values, cuts, gamma: float, lam: float) -> torch.Tensor:
    """Generalised advantage estimates, (T, E), for a task that never terminates.

    ``values[t] = V(s_t)``; ``next_values[t] = V(s_{t+1})`` of the *same* episode, i.e. of the
    pre-reset observation where the episode was cut after step t (``cuts[t]`` True). At a cut
    the TD error still bootstraps from V(s_T) (a time limit is not an end of the task); only
    the advantage recursion stops, since step t+1 belongs to the next episode.
    """
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(rewards[0])
    for t in reversed(range(rewards.shape[0])):
        delta = rewards[t] + gamma * next_values[t] - values[t]
        last = delta + gamma * lam * (1.0 - cuts[t].float()) * last
        adv[t] = last
    return adv


class PPO:
    """PPO as a :class:`training.runner.Algorithm`: set-up (and the expert start) in the
    constructor, one rollout + learning phase per :meth:`update`."""

    name = "ppo"

    def __init__(self, cfg: PPOConfig, spec: SystemSpec, run: Run, progress: bool = False):
        if (spec.n_sensors, spec.n_channels) != (cfg.n_sensors, cfg.n_channels):
            raise ValueError("config N, M do not match the system spec")
        self.cfg, self.spec = cfg, spec
        set_torch_threads(cfg.torch_threads)
        torch.manual_seed(cfg.seed)
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.actor, self.critic = make_actor(cfg, spec), make_critic(cfg, spec)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, eps=1e-5)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, eps=1e-5)
        self.num_updates = cfg.num_updates
        ckpt = run.ckpt
        if ckpt is not None:
            self.actor.load_state_dict(ckpt["actor"])
            self.critic.load_state_dict(ckpt["critic"])
            self.actor_opt.load_state_dict(ckpt["actor_opt"])
            self.critic_opt.load_state_dict(ckpt["critic_opt"])
            self.gen.set_state(ckpt["generator"])
        self.use_expert = cfg.cloning.expert != "none" and cfg.expert_coef > 0
        self._use_system(spec)
        self.window = deque(maxlen=20)
        if ckpt is None and cfg.init_from:
            self._warm_start(cfg.init_from)
        if ckpt is None and cfg.cloning.expert != "none":
            # Expert start, then the start is the best so far: selection never ships worse.
            self._expert_start(run, progress)
            mse = run.selection.mark_start(self)
            run.log.write({"update": 0, "episodes": 0, "slots": 0, "eval_det_mse": mse,
                           "eval_best_mse": mse, "eval_best_update": 0, "update_s": 0.0,
                           "expert_start": cfg.cloning.expert})
            run.checkpoint(self, 0, False)

    def _use_system(self, spec: SystemSpec) -> None:
        """Roll out, reward and evaluate on ``spec`` from now on."""
        cfg = self.cfg
        self.spec, self.n, self.m = spec, spec.n_sensors, spec.n_channels
        self.dim = virtual_dim(cfg.scenario, self.n, self.m, cfg.mapping)
        self.floor = CostTable(spec.plant_matrices()).floor()
        self.envs = RemoteEstimationVectorEnv(spec, cfg.scenario, num_envs=cfg.num_envs,
                                              mapping=cfg.mapping,
                                              episode_length=cfg.episode_length)
        self.expert = make_expert(cfg, spec) if self.use_expert else None

    def _expert_start(self, run: Run, progress: bool) -> None:
        clone(self.actor, [self.spec], self.cfg, self.cfg.seed, run.deadline, run.log.write,
              progress)

    def _warm_start(self, path) -> None:
        source, source_cfg, _ = load_actor(path)
        if (source_cfg.actor, source_cfg.scenario, source_cfg.mapping) != (
                self.cfg.actor, self.cfg.scenario, self.cfg.mapping) or self.cfg.actor != "pairs":
            raise ValueError(f"init_from: {path} holds a {source_cfg.actor} actor for scenario "
                             f"{source_cfg.scenario} ({source_cfg.mapping}); a 'pairs' actor of "
                             f"this scenario and mapping is needed")
        self.actor.load_state_dict(source.state_dict())  # weights only: no system constant

    def policy_weights(self) -> dict:
        return {k: v.clone() for k, v in self.actor.state_dict().items()}

    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict(),
                "critic": self.critic.state_dict(), "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(), "generator": self.gen.get_state()}

    def describe(self) -> str:
        cfg = self.cfg
        return f"ppo s{cfg.scenario} {cfg.mapping} " + (
            "generalist" if cfg.generalist else f"({cfg.n_sensors},{cfg.n_channels})")

    def postfix(self, record: dict) -> dict:
        return {"avg_sum_mse": f"{np.mean(self.window):.2f}", "kl": f"{record['approx_kl']:.4f}"}

    def deterministic_eval(self, weights: dict | None = None, slots: int | None = None,
                           seed: int = EVAL_SEED) -> float:
        """Average sum MSE of the actor's mean (or of ``weights``) on a fixed seed (CRN)."""
        slots = slots or self.cfg.selection.eval_slots
        mse = self._mse(self._actor_for(weights), self.spec, slots, seed)
        return mse if math.isfinite(mse) else math.inf

    def _actor_for(self, weights: dict | None) -> nn.Module:
        """The actor, or a fresh one holding ``weights``."""
        if weights is None:
            return self.actor
        actor = make_actor(self.cfg, self.spec)
        actor.load_state_dict(weights)
        return actor

    def _mse(self, actor: nn.Module, spec: SystemSpec, slots: int, seed: int) -> float:
        """Average sum MSE of ``actor``'s mean on ``spec`` (``core.evaluate``, eval_envs runs)."""
        cfg = self.cfg
        policy = virtual_action_policy(torch_mean_fn(actor), spec, cfg.scenario, cfg.mapping)
        return float(evaluate_policy(spec, cfg.scenario, policy, slots=slots, seed=seed,
                                     num_envs=cfg.selection.eval_envs).mean)

    def finish(self) -> None:
        return None  # model selection's final check is the runner's (runner.Selection)

    def rollout(self, update: int) -> dict:
        """One episode of T slots in each env, sampled from the current policy."""
        cfg, actor = self.cfg, self.actor
        n, m = self.n, self.m
        T, E, D = cfg.episode_length, cfg.num_envs, self.dim
        obs_dim = n + n * m
        buf = {"obs": torch.zeros((T, E, obs_dim)),
               "boot": torch.zeros((T, E, obs_dim)),  # s_{t+1} of the same episode
               "act": torch.zeros((T, E, D)), "logp": torch.zeros((T, E)),
               "cut": torch.zeros((T, E), dtype=torch.bool), "expert": torch.zeros((T, E, D))}
        cost = np.zeros((T, E))
        obs, _ = self.envs.reset(seed=rollout_seed(cfg.seed, update, E))
        for t in range(T):
            obs_t = torch.as_tensor(obs, dtype=torch.float32)
            with torch.no_grad():
                mean, std = actor(*split_obs(obs_t, n, m))
                action = mean + std * torch.randn(mean.shape, generator=self.gen)
                logp = Normal(mean, std).log_prob(action).sum(-1)
            if self.use_expert:
                aoi_np, csi_np = split_observation(obs_t.numpy(), n, m)
                buf["expert"][t] = torch.as_tensor(expert_targets(
                    self.expert, cfg.scenario, cfg.mapping, self.spec, aoi_np, csi_np),
                    dtype=torch.float32)
            obs, _, _, trunc, info = self.envs.step(action.numpy())
            boot = obs.copy()
            if trunc.any():
                boot[info["_final_obs"]] = info["final_obs"][info["_final_obs"]]
            buf["obs"][t], buf["act"][t], buf["logp"][t] = obs_t, action, logp
            buf["boot"][t] = torch.as_tensor(boot, dtype=torch.float32)
            buf["cut"][t] = torch.as_tensor(trunc)
            cost[t] = info["cost"]
        buf["cost"] = cost
        return buf

    def update(self, update: int) -> dict:
        cfg, actor, critic = self.cfg, self.actor, self.critic
        n, m = self.n, self.m
        T, E, D = cfg.episode_length, cfg.num_envs, self.dim
        tu = time.perf_counter()
        buf = self.rollout(update)
        cost = buf["cost"]
        reward = transform_reward(cost, cfg.reward_scale, self.floor)
        clipped = int((reward < -cfg.reward_clip).sum())
        rew = torch.as_tensor(np.maximum(reward, -cfg.reward_clip), dtype=torch.float32)
        env_time = time.perf_counter() - tu

        # ---- advantages and critic targets ---------------------------------------------
        flat_obs = buf["obs"].reshape(T * E, -1)
        with torch.no_grad():
            values = critic(*split_obs(flat_obs, n, m)).reshape(T, E)
            next_values = critic(*split_obs(buf["boot"].reshape(T * E, -1), n, m)).reshape(T, E)
        adv = gae(rew, values, next_values, buf["cut"], cfg.gamma, cfg.gae_lambda)
        returns = adv + values if cfg.value_target == "gae" else rew + cfg.gamma * next_values

        # ---- policy and critic update ----------------------------------------------------
        b_aoi, b_csi = split_obs(flat_obs, n, m)
        b_act, b_logp = buf["act"].reshape(T * E, D), buf["logp"].reshape(-1)
        b_adv, b_ret, b_val = adv.reshape(-1), returns.reshape(-1), values.reshape(-1)
        b_expert = buf["expert"].reshape(T * E, D)
        expert_w = cfg.expert_coef * cfg.expert_decay ** update if self.use_expert else 0.0
        warming_up = cfg.cloning.expert != "none" and update < cfg.critic_warmup
        n_batch = T * E
        stats = {"pg_loss": [], "v_loss": [], "entropy": [], "approx_kl": [], "clipfrac": []}
        for _ in range(cfg.update_epochs):
            perm = torch.randperm(n_batch, generator=self.gen)
            for lo in range(0, n_batch, cfg.minibatch_size):
                idx = perm[lo:lo + cfg.minibatch_size]
                mean, std = actor(b_aoi[idx], b_csi[idx])
                dist = Normal(mean, std)
                logratio = dist.log_prob(b_act[idx]).sum(-1) - b_logp[idx]
                mb_adv = b_adv[idx]
                if cfg.norm_adv:
                    mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                pg_loss, ratio, logratio = clipped_surrogate(logratio, mb_adv, cfg.clip_coef,
                                                             cfg.max_logratio)
                with torch.no_grad():
                    stats["approx_kl"].append(((ratio - 1) - logratio).mean().item())
                    stats["clipfrac"].append(((ratio - 1).abs() > cfg.clip_coef).float().mean().item())
                entropy = dist.entropy().sum(-1).mean()
                bonus = entropy / D if cfg.entropy_per_dim else entropy
                actor_loss = pg_loss - cfg.ent_coef * bonus
                if expert_w > 0:
                    actor_loss = actor_loss + expert_w * ((mean - b_expert[idx]) ** 2).mean()
                if not warming_up:
                    self.actor_opt.zero_grad()
                    actor_loss.backward()
                    nn.utils.clip_grad_norm_(actor.parameters(), cfg.max_grad_norm)
                    self.actor_opt.step()

                v_loss = ((critic(b_aoi[idx], b_csi[idx]) - b_ret[idx]) ** 2).mean()
                self.critic_opt.zero_grad()
                v_loss.backward()
                nn.utils.clip_grad_norm_(critic.parameters(), cfg.max_grad_norm)
                self.critic_opt.step()
                stats["pg_loss"].append(pg_loss.item())
                stats["v_loss"].append(v_loss.item())
                stats["entropy"].append(entropy.item())

        var_ret = b_ret.var().item()
        explained_var = float("nan") if var_ret == 0 else 1 - (b_ret - b_val).var().item() / var_ret
        avg_mse = float(cost.mean())
        self.window.append(avg_mse)
        done_updates = update + 1
        record = {
            "update": done_updates, "episodes": min(done_updates * E, cfg.episodes),
            "slots": done_updates * E * T, "avg_sum_mse": avg_mse,
            "reward": float(rew.mean()), "explained_variance": explained_var,
            "std": float(std.detach().mean()), **{k: float(np.mean(v)) for k, v in stats.items()},
            "env_s": env_time, "update_s": time.perf_counter() - tu,
            "clipped_rewards": clipped, "critic_only": warming_up,
        }
        if clipped or not all(math.isfinite(record[k]) for k in ("pg_loss", "v_loss")):
            warnings.warn(f"update {done_updates}: {clipped} rewards clipped at "
                          f"-{cfg.reward_clip:g} (costs up to {float(cost.max()):.3g}); "
                          f"pg_loss {record['pg_loss']:.3g}, v_loss {record['v_loss']:.3g}: "
                          "the policy is diverging", RuntimeWarning, stacklevel=2)
        return record


def train(cfg: PPOConfig, spec: SystemSpec, out_dir, *, algorithm: type | None = None,
          **options) -> dict:
    """Train PPO (or ``algorithm``, e.g. ``training.generalist.Generalist``):
    :func:`training.runner.train` with its options."""
    return runner_train(algorithm or PPO, cfg, spec, out_dir, **options)


def load_actor(checkpoint_path, which: str = "best") -> tuple[Actor, PPOConfig, SystemSpec]:
    """The trained actor (eval mode), its config and its system from a PPO checkpoint.

    ``which="best"``: the actor of the best periodic deterministic evaluation (falls back to
    the last one when there was none); ``"last"``: the final parameters.
    """
    ckpt, cfg, spec = load_run(checkpoint_path, PPO.name, PPOConfig)
    actor = make_actor(cfg, spec)
    best = ckpt.get("best") or {}
    state = best.get("actor") if which == "best" and best.get("actor") is not None else ckpt["actor"]
    actor.load_state_dict(state)
    actor.selected = {"which": which if state is not ckpt["actor"] else "last",
                      "update": best.get("update") if state is not ckpt["actor"] else ckpt["update"],
                      "eval_det_mse": best.get("mse") if state is not ckpt["actor"] else None}
    return actor.eval(), cfg, spec

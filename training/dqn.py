"""DQN over the enumerated Scenario-1 actions: the paper's benchmark (Table II, DQN column).

Scenario 1 (OMA) assigns M distinct sensors to the M channels: N!/(N-M)! joint actions
(120 at (6,3), 30,240 at (10,5)), each one output of the Q network. This is what the paper
compares its PPO with, and like the paper it is meant for small systems such as (6,3).

Settings of Table II: epsilon from 1, multiplied by 0.999 every env step down to 0.01;
minibatch 128; replay buffer 1000 N M transitions; target network copied every 24 gradient
steps; discount 0.95. Not in the paper (explicit fields): learning rate (the PPO critic's
1e-3), the network (the PPO critic's widths), the reward / observation scaling (as PPO).
Every episode ends in a truncation, where the target bootstraps from the pre-reset state.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import nn

from core.env import RemoteEstimationVectorEnv
from core.evaluate import evaluate_policy
from core.mapping import Allocation
from core.plant import CostTable
from core.spec import SystemSpec
from training.common import (BaseConfig, ObsNorm, load_run, mlp, rollout_seed, set_torch_threads,
                             split_obs, transform_reward)
from training.runner import EVAL_SEED, Run
from training.runner import train as runner_train

MAX_ACTIONS = 200_000


@dataclass
class DQNConfig(BaseConfig):
    """Hyperparameters; defaults are Table II's DQN column unless a docstring says otherwise.
    The shared fields (system, seed, episodes, widths, scaling, checkpoints, ``selection``:
    the greedy Q policy's model selection) are :class:`training.common.BaseConfig`'s."""

    scenario: int = 1
    """Always 1: the enumerated OMA assignment."""
    n_sensors: int = 6
    """N."""
    n_channels: int = 3
    """M."""
    num_envs: int = 4
    """Parallel envs (deviation, for wall time); one gradient step per vector step."""
    eps_start: float = 1.0
    """Initial exploration epsilon."""
    eps_decay: float = 0.999
    """Epsilon is multiplied by this every vector step."""
    eps_min: float = 0.01
    """Minimum epsilon."""
    buffer_per_nm: int = 1000
    """Replay buffer length is this times N M."""
    target_every: int = 24
    """Gradient steps between target network copies."""
    lr: float = 1e-3
    """Adam learning rate (not in the paper; the PPO critic's)."""
    learning_starts: int = 512
    """Transitions in the buffer before learning starts."""

    n_actions: int = field(default=0, metadata={"derived": True})
    """N!/(N-M)!."""
    buffer_size: int = field(default=0, metadata={"derived": True})
    """buffer_per_nm N M."""

    def finalize(self) -> "DQNConfig":
        if self.scenario != 1:
            raise ValueError("scenario: the DQN benchmark is for scenario 1 only")
        n, m = self.n_sensors, self.n_channels
        self.n_actions = math.perm(n, min(n, m))
        if self.n_actions > MAX_ACTIONS:
            raise ValueError(f"N!/(N-M)! = {self.n_actions} actions: too many for the DQN "
                             f"benchmark (limit {MAX_ACTIONS})")
        self.finalize_base()
        self.buffer_size = self.buffer_per_nm * n * m
        return self



def action_table(n_sensors: int, n_channels: int) -> np.ndarray:
    """(N!/(N-M)!, N) int64: channel of every sensor (-1 = none) for each joint action;
    action i sends sensor ``perm[m]`` on channel m (itertools.permutations order)."""
    k = min(n_sensors, n_channels)
    perms = np.array(list(itertools.permutations(range(n_sensors), k)), dtype=np.int64)
    table = np.full((len(perms), n_sensors), -1, dtype=np.int64)
    np.put_along_axis(table, perms, np.broadcast_to(np.arange(k), perms.shape), axis=1)
    return table


class QNetwork(nn.Module):
    """(AoI, CSI) -> Q values of every joint assignment, (B, N!/(N-M)!)."""

    def __init__(self, cfg: DQNConfig, gain_levels):
        super().__init__()
        self.norm = ObsNorm(cfg.n_sensors, cfg.n_channels, cfg.obs_norm, gain_levels,
                            cfg.aoi_scale)
        self.net = mlp(self.norm.in_dim, list(cfg.hidden), cfg.n_actions)

    def forward(self, aoi, csi):
        return self.net(self.norm(aoi, csi))


class DQN:
    """The DQN benchmark as a :class:`training.runner.Algorithm`."""

    name = "dqn"

    def __init__(self, cfg: DQNConfig, spec: SystemSpec, run: Run, progress: bool = False):
        self.cfg, self.spec = cfg, spec
        set_torch_threads(cfg.torch_threads)
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        n, m = cfg.n_sensors, cfg.n_channels
        gains = spec.gain_levels_array
        self.q, self.target = QNetwork(cfg, gains), QNetwork(cfg, gains)
        self.target.load_state_dict(self.q.state_dict())
        self.opt = torch.optim.Adam(self.q.parameters(), lr=cfg.lr)
        self.table = action_table(n, m)
        obs_dim = n + n * m
        self.buffer = {"obs": np.zeros((cfg.buffer_size, obs_dim), np.float32),
                       "next": np.zeros((cfg.buffer_size, obs_dim), np.float32),
                       "act": np.zeros(cfg.buffer_size, np.int64),
                       "rew": np.zeros(cfg.buffer_size, np.float32)}
        self.state = {"pos": 0, "full": False, "eps": cfg.eps_start, "grad_steps": 0}
        self.num_updates = cfg.num_updates
        if run.ckpt is not None:
            ckpt = run.ckpt
            self.q.load_state_dict(ckpt["q"])
            self.target.load_state_dict(ckpt["target"])
            self.opt.load_state_dict(ckpt["opt"])
            self.rng.bit_generator.state = ckpt["rng"]
            torch.set_rng_state(ckpt["torch_rng"])
            for name, arr in self.buffer.items():
                arr[:] = ckpt["buffer"][name]
            self.state.update(ckpt["state"])
        self.floor = CostTable(spec.plant_matrices()).floor()
        self.envs = RemoteEstimationVectorEnv(spec, 1, num_envs=cfg.num_envs,
                                              episode_length=cfg.episode_length)

    def state_dict(self) -> dict:
        return {"q": self.q.state_dict(), "target": self.target.state_dict(),
                "opt": self.opt.state_dict(), "rng": self.rng.bit_generator.state,
                "torch_rng": torch.get_rng_state(), "buffer": self.buffer,
                "state": dict(self.state)}

    def describe(self) -> str:
        return f"dqn s1 ({self.cfg.n_sensors},{self.cfg.n_channels})"

    def postfix(self, record: dict) -> dict:
        return {"avg_sum_mse": f"{record['avg_sum_mse']:.2f}", "eps": f"{record['epsilon']:.3f}"}

    def finish(self) -> None:
        return None

    def policy_weights(self) -> dict:
        return {k: v.clone() for k, v in self.q.state_dict().items()}

    def deterministic_eval(self, weights: dict | None = None, slots: int | None = None,
                           seed: int = EVAL_SEED) -> float:
        """Average sum MSE of the greedy Q policy (of ``weights``) on a fixed seed (CRN)."""
        q = self.q
        if weights is not None:
            q = QNetwork(self.cfg, self.spec.gain_levels_array)
            q.load_state_dict(weights)
        policy = greedy_policy(q, self.table, self.spec.radio.p_max_w)
        sel = self.cfg.selection
        mse = float(evaluate_policy(self.spec, 1, policy, slots=slots or sel.eval_slots,
                                    seed=seed, num_envs=sel.eval_envs).mean)
        return mse if math.isfinite(mse) else math.inf

    def update(self, update: int) -> dict:
        cfg, q, target, rng, state, buf = self.cfg, self.q, self.target, self.rng, self.state, \
            self.buffer
        n, m, E, T = cfg.n_sensors, cfg.n_channels, cfg.num_envs, cfg.episode_length
        p_max = self.spec.radio.p_max_w
        tu = time.perf_counter()
        obs, _ = self.envs.reset(seed=rollout_seed(cfg.seed, update, E))
        costs, losses = [], []
        for _ in range(T):
            with torch.no_grad():
                greedy = q(*split_obs(torch.from_numpy(obs), n, m)).argmax(-1).numpy()
            explore = rng.random(E) < state["eps"]
            action = np.where(explore, rng.integers(0, cfg.n_actions, E), greedy)
            channel = self.table[action]
            alloc = Allocation(channel, np.where(channel >= 0, p_max, 0.0))
            nxt, _, _, trunc, info = self.envs.step_allocation(alloc)
            boot = nxt.copy()
            if trunc.any():
                boot[info["_final_obs"]] = info["final_obs"][info["_final_obs"]]
            reward = transform_reward(info["cost"], cfg.reward_scale, self.floor)
            idx = (state["pos"] + np.arange(E)) % cfg.buffer_size
            buf["obs"][idx], buf["next"][idx], buf["act"][idx], buf["rew"][idx] = \
                obs, boot, action, reward
            state["full"] = state["full"] or state["pos"] + E >= cfg.buffer_size
            state["pos"] = int((state["pos"] + E) % cfg.buffer_size)
            obs = nxt
            costs.append(info["cost"].mean())
            state["eps"] = max(cfg.eps_min, state["eps"] * cfg.eps_decay)
            size = cfg.buffer_size if state["full"] else state["pos"]
            if size >= max(cfg.learning_starts, cfg.minibatch_size):
                b = rng.integers(0, size, cfg.minibatch_size)
                o, o2 = torch.from_numpy(buf["obs"][b]), torch.from_numpy(buf["next"][b])
                with torch.no_grad():  # no termination: always bootstrap
                    y = torch.from_numpy(buf["rew"][b]) + cfg.gamma * target(
                        *split_obs(o2, n, m)).max(-1).values
                qa = q(*split_obs(o, n, m)).gather(1, torch.from_numpy(buf["act"][b])[:, None])[:, 0]
                loss = nn.functional.smooth_l1_loss(qa, y)
                self.opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(q.parameters(), cfg.max_grad_norm)
                self.opt.step()
                losses.append(loss.item())
                state["grad_steps"] += 1
                if state["grad_steps"] % cfg.target_every == 0:
                    target.load_state_dict(q.state_dict())
        done_updates = update + 1
        return {"update": done_updates, "episodes": min(done_updates * E, cfg.episodes),
                "slots": done_updates * E * T, "avg_sum_mse": float(np.mean(costs)),
                "loss": float(np.mean(losses)) if losses else None,
                "epsilon": state["eps"], "update_s": time.perf_counter() - tu}


def train(cfg: DQNConfig, spec: SystemSpec, out_dir, **options) -> dict:
    """Train the DQN benchmark: :func:`training.runner.train`, the same run folder, resume
    contract and runner as PPO."""
    return runner_train(DQN, cfg, spec, out_dir, **options)


def greedy_policy(q: QNetwork, table: np.ndarray, p_max: float):
    """policy(aoi, csi, slot) -> Allocation acting greedily on ``q``."""
    def policy(aoi, csi, slot=0):
        aoi_t = torch.as_tensor(np.asarray(aoi), dtype=torch.float32)
        csi_t = torch.as_tensor(np.asarray(csi), dtype=torch.float32)
        with torch.no_grad():
            channel = table[q(aoi_t, csi_t).argmax(-1).numpy()]
        return Allocation(channel, np.where(channel >= 0, p_max, 0.0))

    return policy


def load_dqn_policy(checkpoint_path, which: str = "best"):
    """(policy(aoi, csi, slot) -> Allocation, spec) acting greedily on the trained Q network:
    ``which="best"`` the model selection's (falls back to the last), ``"last"`` the final."""
    ckpt, cfg, spec = load_run(checkpoint_path, DQN.name, DQNConfig)
    q = QNetwork(cfg, spec.gain_levels_array)
    best = (ckpt.get("best") or {}).get("actor")
    q.load_state_dict(best if which == "best" and best is not None else ckpt["q"])
    q.eval()
    return greedy_policy(q, action_table(cfg.n_sensors, cfg.n_channels), spec.radio.p_max_w), spec

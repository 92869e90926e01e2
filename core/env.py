"""The MDP of Section III as a batched simulator, with Gymnasium single and vector envs.

State: AoI ``tau`` (N,) ints >= 1 and the channel levels (N, M). Observation: float32 vector
``[tau_1..tau_N, g_11, g_12, .., g_NM]`` (AoI, then the raw CSI power gains sensor-major);
:func:`split_observation` undoes it. Action: the virtual action of the scenario's mapping
(``core.mapping``), or a real :class:`core.mapping.Allocation` through ``step_allocation``.
Reward of step t: ``-sum_n Tr(f_n^{tau_n(t+1)}(P_bar_n))``, the cost of the first slot the
decision can change. Episodes are truncated (never terminated) after ``episode_length`` steps:
remote estimation is an infinite-horizon task, so learners must bootstrap at the cut.

Common random numbers (:mod:`core.streams`): every env row draws its starts, its channel paths
(one uniform per chain per slot) and its decoding draws (one uniform per sensor per slot) from
the streams of its seed, the same amount whatever the policy does. With the same seed, two
policies see the same channel realisation and the same decoding luck.
"""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from core import access, kernels
from core.access import decode, sample_delivery
from core.channel import MarkovChannels
from core.mapping import Allocation, channel_bits, to_allocation, virtual_dim
from core.plant import CostTable
from core.spec import SystemSpec, generate
from core.streams import BlockDraws, stream_seeds

ENV_ID = "RemoteEstimation-v0"


def split_observation(obs, n_sensors: int, n_channels: int):
    """(..., N + N M) observation -> AoI (..., N) int64 and CSI (..., N, M) float64."""
    obs = np.asarray(obs)
    aoi = np.rint(obs[..., :n_sensors]).astype(np.int64)
    csi = obs[..., n_sensors:].astype(np.float64).reshape(*obs.shape[:-1], n_sensors, n_channels)
    return aoi, csi


def env_system(spec=None, sensors: int | None = None, channels: int | None = None,
               system_seed: int = 0, channels_preset: str = "paper") -> SystemSpec:
    """The system an env simulates: ``spec`` (a :class:`core.spec.SystemSpec`, or the path of a
    spec JSON), else ``generate(sensors, channels, system_seed, gain_levels=channels_preset)``
    with the default (10, 5) system."""
    if spec is None:
        return generate(10 if sensors is None else sensors, 5 if channels is None else channels,
                        system_seed, gain_levels=channels_preset)
    if sensors is not None or channels is not None:
        raise ValueError("sensors: give either spec or sensors/channels, not both")
    return SystemSpec.load(spec) if isinstance(spec, (str, os.PathLike)) else spec


class Simulator:
    """A batch of ``num_envs`` independent copies of the system, stepped together.

    Parameters
    ----------
    spec : core.spec.SystemSpec
    scenario : 1, 2 or 3
    num_envs : int
    mapping : "proposed" or "naive" (scenario 2 only)
    """

    def __init__(self, spec, scenario: int, num_envs: int = 1, mapping: str = "proposed"):
        self.spec = spec
        self.scenario = scenario
        self.mapping = mapping
        self.num_envs = num_envs
        self.n_sensors, self.n_channels = spec.n_sensors, spec.n_channels
        self.action_dim = virtual_dim(scenario, self.n_sensors, self.n_channels, mapping)
        self.radio = spec.radio
        self.channels = MarkovChannels(spec.transitions_array, spec.gain_levels_array)
        self.costs = CostTable(spec.plant_matrices())
        self.aoi = np.ones((num_envs, self.n_sensors), dtype=np.int64)
        self.levels = np.zeros((num_envs, self.n_sensors, self.n_channels), dtype=np.int64)
        self._gains = self.channels.gains(self.levels)
        self._radio_args = kernels.bler_args(self.radio.blocklength, self.radio.rate)
        self._zeros = np.zeros((num_envs, self.n_sensors), dtype=np.int64)  # S3's one chain
        self.seed(None)

    def seed(self, seed) -> None:
        """Row i gets streams from ``seed + i`` (so row i equals a single env seeded so)."""
        roots = [None] * self.num_envs if seed is None else [seed + i for i in range(self.num_envs)]
        streams = [stream_seeds(r) for r in roots]
        self._reset_rngs = [np.random.default_rng(s["start"]) for s in streams]
        n, m = self.n_sensors, self.n_channels
        self._channel_draws = BlockDraws([s["channel"] for s in streams], (n * m,))
        self._decode_draws = BlockDraws([s["decoding"] for s in streams], (n,))

    def reset_rows(self, rows) -> None:
        """Fresh start for ``rows``: AoI 1, channel levels uniformly at random."""
        rows = np.asarray(rows)
        if rows.size == 0:
            return
        self.aoi[rows] = 1
        shape = (self.n_sensors, self.n_channels)
        draws = np.stack([self._reset_rngs[i].random(shape) for i in rows])
        self.levels[rows] = self.channels.initial(draws)
        self._gains = self.channels.gains(self.levels)

    @property
    def gains(self) -> np.ndarray:
        """(num_envs, N, M) current channel power gains (looked up once per change of levels:
        the observation, the mapping and the decoder of a step all read them)."""
        return self._gains

    def observation(self) -> np.ndarray:
        return np.concatenate(
            [self.aoi, self.gains.reshape(self.num_envs, -1)], axis=-1, dtype=np.float32
        )

    def to_allocation(self, actions) -> Allocation:
        return to_allocation(
            self.scenario, actions, self.n_sensors, self.n_channels, self.radio.p_max_w,
            self.mapping, csi=self.gains, radio=self.radio, aoi=self.aoi, costs=self.costs,
        )

    def step(self, allocation: Allocation):
        """Apply a real allocation; returns (cost (num_envs,), delivered (num_envs, N) bool)."""
        decoding = decode(self.scenario, self.gains, allocation, self.radio)
        return self._advance(sample_delivery(decoding, self._decode_draws.next()))

    def step_virtual(self, actions):
        """:meth:`step` of :meth:`to_allocation` (``actions`` (num_envs, D)), the same numbers
        in fewer calls: with the paper's mappings (``proposed``), the mapping, the decoding
        and the draws run as compiled loops over the batch (core.kernels), without the checks
        a caller's allocation needs (the mapping's own output is valid by construction)."""
        actions = np.asarray(actions)
        fast = (actions.dtype in (np.float32, np.float64) and actions.ndim == 2
                and actions.shape == (self.num_envs, self.action_dim)
                and self.mapping == "proposed")
        if not fast:
            return self.step(self.to_allocation(actions))
        actions = kernels.c_array(actions, actions.dtype)
        radio, n, m = self.radio, self.n_sensors, self.n_channels
        uniforms = self._decode_draws.next()
        if self.scenario == 1:
            delivered = kernels.oma_delivery(actions, self._gains, m,
                                             float(radio.p_max_w / radio.noise_w),
                                             self._radio_args, uniforms)
        elif self.scenario == 2:
            channel, power = kernels.map_sic_proposed(actions, n, channel_bits(m), m,
                                                      float(radio.p_max_w))
            delivered = kernels.sic_delivery(self._gains, channel, power, float(radio.noise_w),
                                             self._radio_args, uniforms, access.UNSCHEDULED)
        else:
            _, h = kernels.irc_signatures(actions, self._gains, n, m, float(radio.p_max_w),
                                          float(radio.noise_w))
            step_eps, order = access.irc_sic_rows(h, self._radio_args)
            delivered = kernels.chain_delivery(step_eps, self._zeros, order, uniforms,
                                               access.UNSCHEDULED)
        return self._advance(delivered)

    def _advance(self, delivered):
        """The rest of a slot: AoI, then the channels; returns (cost, delivered)."""
        self.aoi = np.where(delivered, 1, self.aoi + 1)
        # new arrays, as before: a caller may hold the old ones
        levels, self._gains = np.empty_like(self.levels), np.empty(self.levels.shape)
        self.channels.advance(self.levels, self._channel_draws.next(copy=False), self._gains,
                              levels)
        self.levels = levels
        return self.costs(self.aoi).sum(-1), delivered


def _spaces(sim: Simulator):
    n, m = sim.n_sensors, sim.n_channels
    high = np.full(n + n * m, np.inf, dtype=np.float32)
    obs = gym.spaces.Box(np.zeros_like(high), high, dtype=np.float32)
    act = gym.spaces.Box(-1.0, 1.0, (sim.action_dim,), dtype=np.float32)
    return obs, act


class RemoteEstimationVectorEnv(VectorEnv):
    """``num_envs`` copies stepped as one numpy batch; autoreset in the same step.

    On truncation the returned observation is already the reset one; the last observation of
    the finished episode is in ``info["final_obs"]`` (rows flagged by ``info["_final_obs"]``).
    ``info["cost"]`` is the (positive) sum cost and ``info["delivered"]`` who got through.
    ``episode_length=None`` never truncates (long evaluations). ``seed`` seeds the first reset
    (row i from ``seed + i``); the system comes from :func:`env_system`'s arguments (by default
    the (10, 5) system of ``generate(10, 5, seed=0)``, Scenario 3).
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, spec=None, scenario: int = 3, num_envs: int = 8,
                 mapping: str = "proposed", episode_length: int | None = 128,
                 seed: int | None = None, *, sensors: int | None = None,
                 channels: int | None = None, system_seed: int = 0,
                 channels_preset: str = "paper"):
        spec = env_system(spec, sensors, channels, system_seed, channels_preset)
        self.sim = Simulator(spec, scenario, num_envs, mapping)
        self.num_envs = num_envs
        self.episode_length = episode_length
        self.single_observation_space, self.single_action_space = _spaces(self.sim)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._t = np.zeros(num_envs, dtype=np.int64)
        self._seed = seed

    def reset(self, *, seed: int | None = None, options=None):
        seed = self._seed if seed is None else seed
        self._seed = None
        if seed is not None:
            self.sim.seed(seed)
            self.action_space.seed(seed)
        self.sim.reset_rows(np.arange(self.num_envs))
        self._t[:] = 0
        return self.sim.observation(), {}

    def step(self, actions):
        return self._after(*self.sim.step_virtual(actions))

    def step_allocation(self, allocation: Allocation):
        """Step with a real allocation (baseline policies) instead of a virtual action."""
        return self._after(*self.sim.step(allocation))

    def _after(self, cost, delivered):
        self._t += 1
        truncated = (
            np.zeros(self.num_envs, dtype=bool)
            if self.episode_length is None
            else self._t >= self.episode_length
        )
        info = {"cost": cost, "delivered": delivered}
        if truncated.any():
            info["final_obs"] = self.sim.observation()
            info["_final_obs"] = truncated.copy()
            rows = np.flatnonzero(truncated)
            self.sim.reset_rows(rows)
            self._t[rows] = 0
        obs = self.sim.observation()
        return obs, -cost, np.zeros(self.num_envs, dtype=bool), truncated, info


class RemoteEstimationEnv(gym.Env):
    """The single-system Gymnasium env (for libraries such as Stable-Baselines3).

    ``gym.make("RemoteEstimation-v0")`` is Scenario 3 on the (10, 5) system of
    ``generate(10, 5, seed=0)``; the system comes from :func:`env_system`'s arguments
    (``spec=`` a SystemSpec or a spec JSON path, or ``sensors=``, ``channels=``,
    ``system_seed=``, ``channels_preset=``). Seed the randomness with ``reset(seed=...)``.
    """

    metadata = {"render_modes": []}

    def __init__(self, spec=None, scenario: int = 3, mapping: str = "proposed",
                 episode_length: int | None = 128, *, sensors: int | None = None,
                 channels: int | None = None, system_seed: int = 0,
                 channels_preset: str = "paper"):
        spec = env_system(spec, sensors, channels, system_seed, channels_preset)
        self.sim = Simulator(spec, scenario, 1, mapping)
        self.episode_length = episode_length
        self.observation_space, self.action_space = _spaces(self.sim)
        self._t = 0

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        if seed is not None:
            self.sim.seed(seed)
        self.sim.reset_rows(np.arange(1))
        self._t = 0
        return self.sim.observation()[0], {}

    def step(self, action):
        cost, delivered = self.sim.step_virtual(np.asarray(action)[None])
        self._t += 1
        truncated = self.episode_length is not None and self._t >= self.episode_length
        info = {"cost": float(cost[0]), "delivered": delivered[0]}
        return self.sim.observation()[0], -float(cost[0]), False, truncated, info


if ENV_ID not in gym.registry:
    gym.register(
        id=ENV_ID,
        entry_point="core.env:RemoteEstimationEnv",
        vector_entry_point="core.env:RemoteEstimationVectorEnv",
    )

"""The project's structured actor and critic: weights shared across sensors and (sensor, channel)
pairs, a pooled context over sensors, and features computed inside the graph.

``SystemFeatures`` turns the raw state (``aoi`` (B, N), ``csi`` (B, N, M) power gains) into
what a per-pair rule needs and a flat MLP cannot easily compute, from the system's constants
(``core.features``; buffers, so a per-system export bakes them into the ONNX graph):

- the log cost increase ``log(J_n(tau_n + 1) - J_n(1))`` from the cost table, tau clipped to
  ``[1, TAU_CAP]``, relative to its mean over the sensors of the state (per sensor);
- the standardised ``log10 g`` (per pair);
- the decoding success ``1 - eps(g p_max / noise)`` at full power and its log (per pair),
  computed with the same normal approximation as ``core.bler`` (Erf in the graph);
- their sum, the log expected cost reduction of scheduling the pair alone (the OMA greedy's
  score);
- with ``next_slot``: the pair's success at full power one slot on, given its level now, and
  its log (per pair), and how fast the sensor's urgency grows, ``log`` urgency one AoI on
  minus now (per sensor): what waiting a slot costs, which the current state alone does not
  say on systems of different plants and channel laws (``core.features``).

``PairNet`` costs O(N M H) per state, not an MLP per pair: a cheap per-pair embedding is
pooled over sensors (per channel: mean and max) and over channels (per sensor: mean and max),
MLPs turn the pools into per-channel and per-sensor embeddings (O((N + M) H^2)), and each pair's
hidden state is the sum of its own linear embedding and projections of its sensor's and its
channel's (an additive score). A last MLP reads each sensor's pooled pairs. Its outputs per
sensor and per pair are laid out in the virtual action of the mapping (``layout``). No weight
depends on N or M: only the constants do, so one ``PairActor`` can be trained across systems and
given any system (the generalist).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from core.features import TAU_CAP, constant_names, feature_constants
from core.mapping import PRIORITY_SCALE, channel_bits
from core.plant import CostTable
from training.common import mlp

LOG_OK_FLOOR = 1e-30  # success probabilities below this read as this in the log features
PAIR_FEATURES, SENSOR_FEATURES = 5, 2
PRIORITY_NOISE = 0.2  # pack: initial policy std of a priority, in nats of its weight
SCORE_PRIOR_SCALE = 0.5  # assign: the greedy's relative values enter as atanh(this x value)


def layout(scenario: int, mapping: str, n_channels: int) -> tuple[int, int, bool]:
    """(outputs per sensor, outputs per pair, pair outputs first) of a mapping's virtual action."""
    if mapping == "value":
        raise ValueError("mapping: 'value' reads an after-state critic's values "
                         "(training.value), not a policy network's action")
    if mapping == "assign":
        return 0, 1, False
    if mapping == "pack":
        return 2, 1, False  # [priority, power, s_1..s_M]
    if mapping == "choice":
        return 1, 0, False  # the visit-first score
    if mapping == "naive":
        return 2, 0, False
    if scenario == 1:
        return 1, 0, False  # the paper's sort score
    if scenario == 2:
        return channel_bits(n_channels) + 1, 0, False
    return 1, 1, True  # scenario 3, the paper's split: [w_1..w_M, total]


class SystemFeatures(nn.Module):
    """(aoi (B, N), csi (B, N, M)) -> pair features (B, N, M, P), sensor features (B, N, S):
    P, S = ``pair_features``, ``sensor_features`` (5, 2; 7, 3 with ``next_slot``).

    The system's constants (``core.features``, those of ``names``) are non-persistent buffers:
    a state dict holds weights only, so one set of weights can be given any system
    (``load_system``), and ``forward`` can take them as arguments instead (the generalist
    graph's inputs).
    """

    def __init__(self, spec, costs: CostTable | None = None, next_slot: bool = False):
        super().__init__()
        self.next_slot = next_slot
        self.names = constant_names(next_slot)
        self.pair_features = PAIR_FEATURES + 2 * next_slot
        self.sensor_features = SENSOR_FEATURES + next_slot
        self.load_system(spec, costs)

    def load_system(self, spec, costs: CostTable | None = None) -> None:
        """Make these the features of ``spec`` (any N, M)."""
        values = feature_constants(spec, costs)
        for name in self.names:
            self.register_buffer(name, torch.from_numpy(values[name]), persistent=False)

    def constants(self) -> tuple[torch.Tensor, ...]:
        return tuple(getattr(self, name) for name in self.names)

    @staticmethod
    def log_success(csi: torch.Tensor, radio: torch.Tensor) -> torch.Tensor:
        """log(1 - eps(g p_max / noise)) = log Phi(x), elementwise (core.bler's approximation).

        Below x = -3, 1 + erf(x / sqrt 2) cancels in float32 (and differs between torch and
        onnxruntime); there the asymptotic series of log Phi is used instead.
        """
        snr = csi * radio[0]
        log1p = torch.log1p(snr)
        capacity = log1p / math.log(2.0)
        dispersion = torch.clamp(-torch.expm1(-2.0 * log1p), min=1e-12) / math.log(2.0) ** 2
        x = (capacity - radio[2]) * torch.sqrt(radio[1] / dispersion)
        phi = 0.5 * (1.0 + torch.erf(torch.clamp(x, min=-3.0) / math.sqrt(2.0)))
        near = torch.log(torch.clamp(phi, min=LOG_OK_FLOOR))
        t = torch.clamp(x, max=-3.0)
        tail = -0.5 * t * t - torch.log(-t * math.sqrt(2.0 * math.pi)) + torch.log1p(
            -1.0 / (t * t) + 3.0 / t ** 4)
        return torch.clamp(torch.where(x < -3.0, tail, near), min=math.log(LOG_OK_FLOOR))

    @staticmethod
    def log_urgency_at(aoi: torch.Tensor, log_urgency: torch.Tensor) -> torch.Tensor:
        """(B, N) log(J_n(tau_n + 1) - J_n(1)) (core.features' table; tau clipped to TAU_CAP)."""
        tau = torch.clamp(aoi, 0, TAU_CAP).long()[..., None]  # (B, N, 1)
        table = log_urgency.expand(aoi.shape[0], -1, -1)  # (B, N, TAU_CAP + 1)
        return torch.gather(table, 2, tau)[..., 0]

    @staticmethod
    def next_success(log10_g: torch.Tensor, next_ok: torch.Tensor,
                     log_levels: torch.Tensor) -> torch.Tensor:
        """(B, N, M) the pairs' success at full power one slot on, from the level of each gain
        (``log10_g`` (B, N, M): the nearest level in log10) and core.features' ``next_ok``
        table (N, M, H)."""
        level = torch.argmin((log10_g[..., None] - log_levels).abs(), -1, keepdim=True)
        return torch.gather(next_ok.expand(log10_g.shape[0], -1, -1, -1), 3, level)[..., 0]

    def forward(self, aoi: torch.Tensor, csi: torch.Tensor, system=None):
        consts = self.constants() if system is None else system
        log_urgency, gain_norm, radio = consts[:3]
        log_u = self.log_urgency_at(aoi, log_urgency)
        rel_u = log_u - log_u.mean(-1, keepdim=True)  # relative to the state's sensors
        log_ok = self.log_success(csi, radio)
        ok = torch.exp(log_ok)
        log10_g = torch.log10(torch.clamp(csi, min=1e-30))
        log_g = (log10_g - gain_norm[0]) / gain_norm[1]
        rel = rel_u[..., None].expand_as(csi)
        pair = [rel / 10, log_g, ok, log_ok / 10, (rel + log_ok) / 10]
        sensor = [rel_u / 10, torch.clamp(aoi, max=TAU_CAP) / 10]
        if self.next_slot:
            next_ok = self.next_success(log10_g, *consts[3:])
            pair += [next_ok, torch.log(torch.clamp(next_ok, min=LOG_OK_FLOOR)) / 10]
            sensor.append((self.log_urgency_at(aoi + 1, log_urgency) - log_u) / 10)
        return torch.stack(pair, -1), torch.stack(sensor, -1)


class FlatFeatures(nn.Module):
    """``SystemFeatures`` flattened, (B, N M 5 + N 2): the input of a flat MLP (an ablation)."""

    def __init__(self, spec, costs: CostTable | None = None):
        super().__init__()
        self.features = SystemFeatures(spec, costs)
        self.in_dim = spec.n_sensors * (spec.n_channels * PAIR_FEATURES + SENSOR_FEATURES)

    def forward(self, aoi: torch.Tensor, csi: torch.Tensor) -> torch.Tensor:
        pair, sensor = self.features(aoi, csi)
        return torch.cat([pair.flatten(1), sensor.flatten(1)], -1)


class PairNet(nn.Module):
    """Sensor and channel embeddings combined per pair; see the module docstring.

    ``forward`` takes pair features (B, N, M, P) and sensor features (B, N, S) (P, S: those
    of ``SystemFeatures``) and returns per-pair hidden states (B, N, M, H) and per-sensor ones
    (B, N, H).
    """

    def __init__(self, hidden: int = 64, pair_features: int = PAIR_FEATURES,
                 sensor_features: int = SENSOR_FEATURES):
        super().__init__()
        self.pair_embed = nn.Linear(pair_features, hidden)
        self.pair_in = nn.Linear(pair_features, hidden)
        self.sensor_in = mlp(sensor_features + 2 * hidden, [hidden], hidden)
        self.channel_in = mlp(2 * hidden, [hidden], hidden)
        self.sensor_to_pair = nn.Linear(hidden, hidden, bias=False)
        self.channel_to_pair = nn.Linear(hidden, hidden, bias=False)
        self.sensor = mlp(3 * hidden, [hidden], hidden)

    def forward(self, pair: torch.Tensor, sensor: torch.Tensor):
        e = torch.relu(self.pair_embed(pair))  # (B, N, M, H)
        per_sensor = torch.relu(self.sensor_in(torch.cat([sensor, e.mean(2), e.amax(2)], -1)))
        per_channel = torch.relu(self.channel_in(torch.cat([e.mean(1), e.amax(1)], -1)))
        h = torch.relu(self.pair_in(pair) + self.sensor_to_pair(per_sensor)[:, :, None]
                       + self.channel_to_pair(per_channel)[:, None])
        s = torch.cat([h.mean(2), h.amax(2), per_sensor], -1)
        return h, torch.relu(self.sensor(s))


class PairActor(nn.Module):
    """(AoI, CSI) -> mean (tanh) and std (softplus) of the virtual action of ``mapping``."""

    def __init__(self, spec, scenario: int, mapping: str, hidden: int = 64, init_std: float = 0.05,
                 costs: CostTable | None = None, next_slot: bool = False):
        super().__init__()
        self.features = SystemFeatures(spec, costs, next_slot)
        self.net = PairNet(hidden, self.features.pair_features, self.features.sensor_features)
        self.per_sensor, self.per_pair, self.pair_first = layout(scenario, mapping, spec.n_channels)
        self.pair_head = nn.Linear(hidden, 2 * self.per_pair) if self.per_pair else None
        self.sensor_head = nn.Linear(hidden, 2 * self.per_sensor) if self.per_sensor else None
        for head in (self.pair_head, self.sensor_head):
            if head is not None:
                nn.init.orthogonal_(head.weight, 0.01)
                nn.init.zeros_(head.bias)
                k = head.out_features // 2
                nn.init.constant_(head.bias[k:], math.log(math.expm1(init_std)))
        # pack's priorities and choice's scores start at the greedy's order (log urgency)
        self.priority_prior = mapping in ("pack", "choice")
        self.score_prior = mapping == "assign"
        if self.score_prior:  # the prior alone at init: the greedy's assignment
            with torch.no_grad():
                self.pair_head.weight[0] = 0.0
                self.pair_head.bias[0] = 0.0
        if self.priority_prior:
            with torch.no_grad():
                self.sensor_head.weight[0] = 0.0  # the prior alone at init
                # priorities act as exp(PRIORITY_SCALE a): explore them in log-weight units
                self.sensor_head.bias[self.per_sensor] = math.log(
                    math.expm1(PRIORITY_NOISE / PRIORITY_SCALE))
        if mapping == "pack":  # start at full power, every channel allowed
            with torch.no_grad():
                self.sensor_head.bias[1] = 2.0
                self.pair_head.bias[0] = 2.0

    def load_system(self, spec, costs: CostTable | None = None) -> None:
        self.features.load_system(spec, costs)

    def _raw(self, aoi, csi, system=None):
        pair, sensor = self.features(aoi, csi, system)
        h, s = self.net(pair, sensor)
        b, n = aoi.shape[0], aoi.shape[1]
        parts = []
        if self.per_pair:
            out = self.pair_head(h)  # (B, N, M, 2 k)
            k = self.per_pair
            parts.append((out[..., :k].reshape(b, n, -1), out[..., k:].reshape(b, n, -1)))
        if self.per_sensor:
            out = self.sensor_head(s)  # (B, N, 2 k)
            k = self.per_sensor
            parts.append((out[..., :k], out[..., k:]))
        if self.score_prior:  # assign: start from the greedy's values w_n (1 - eps_nm) / max
            log_value = pair[..., 4] * 10  # SystemFeatures' fifth pair feature is that log / 10
            top = log_value.amax((1, 2), keepdim=True)
            prior = torch.atanh(SCORE_PRIOR_SCALE * torch.exp(log_value - top)).reshape(b, n, -1)
            parts[0] = (parts[0][0] + prior, parts[0][1])
        if not self.pair_first:
            parts = parts[::-1]
        if self.priority_prior:  # pack, choice: start from the exact greedy order (log urgency)
            rel_u = sensor[..., 0] * 10  # SystemFeatures' first sensor feature is rel_u / 10
            prior = torch.atanh(torch.clamp(rel_u / PRIORITY_SCALE, -0.999, 0.999))
            first = parts[0][0]
            parts[0] = (torch.cat([first[..., :1] + prior[..., None], first[..., 1:]], -1),
                        parts[0][1])
        mean = torch.cat([p[0] for p in parts], -1).reshape(b, -1)
        std = torch.cat([p[1] for p in parts], -1).reshape(b, -1)
        return mean, std

    def forward(self, aoi, csi, system=None):
        mean, std = self._raw(aoi, csi, system)
        return torch.tanh(mean), nn.functional.softplus(std) + 1e-5

    def mean(self, aoi, csi, system=None):
        """The deterministic deployment action (``system``: constants, else the loaded ones)."""
        return torch.tanh(self._raw(aoi, csi, system)[0])


class PairCritic(nn.Module):
    """(AoI, CSI) -> V(s) (B,): a sum over sensors of a shared per-sensor value."""

    def __init__(self, spec, hidden: int = 64, costs: CostTable | None = None,
                 next_slot: bool = False):
        super().__init__()
        self.features = SystemFeatures(spec, costs, next_slot)
        self.net = PairNet(hidden, self.features.pair_features, self.features.sensor_features)
        self.head = nn.Linear(hidden, 1)

    def load_system(self, spec, costs: CostTable | None = None) -> None:
        self.features.load_system(spec, costs)

    def forward(self, aoi, csi):
        _, s = self.net(*self.features(aoi, csi))
        return self.head(s).squeeze(-1).sum(-1)

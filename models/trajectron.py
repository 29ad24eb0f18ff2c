"""Trajectron++ (Salzmann et al., ECCV 2020), batched over scenes and agents.

Top to bottom, per node type (VEHICLE, PEDESTRIAN each have their own parameters, as in the original):
1. States from `batch.hist` / `batch.heading`: position, velocity, acceleration (backward differences, so
   the current state never sees the future), vehicles also heading and heading rate; standardised with
   the original nuScenes / ETH constants (`STANDARDISATION`), positions relative to the agent's current
   position and divided by the attention radius.
2. Node history LSTM (32) over the standardised states.
3. Edge encoders: for every neighbour type, the standardised states of the neighbours within the
   attention radius at the current frame, relative to the node's current state on the shared dimensions,
   are summed (masked distance tensors, one einsum), concatenated with the node's states and run through
   that edge type's LSTM (32); encodings of edge types without neighbours are zeroed; additive attention
   (query: node history) combines the edge types, followed by dropout.
4. Map CNN (vehicles, `use_map`) on agent-centric heading-rotated patches scaled to [-1, 1] -> 32.
5. Bidirectional-LSTM future encoder (training only; its final [h_f, h_b, c_f, c_b], 128) -> posterior
   q(z|x,y); MLP prior p(z|x); one categorical latent with 25 values, logits mean-centred, and clipped
   (annealed clip) in training only, as in the original.
6. GRU decoder (128): per step a bivariate Gaussian over the control (pedestrians: velocity; vehicles:
   yaw rate and acceleration), the sampled control is fed back.
7. Dynamics: single integrator (pedestrians), unicycle (vehicles); in training the control Gaussians
   are propagated to position Gaussians (means integrated, covariances by linearisation), at test time
   a fresh draw of the per-step control Gaussians (or their means) is integrated, as in the original,
   so every predicted position comes from controls.

Loss: -ELBO = -(sum_t min(log p(y_t|x), 6) - w_kl * max(KL(q||p), 0.07) + I_p(x; z)), with p(y_t|x) the
per-step mixture over the 25 latent values weighted by q, the KL weight annealed by a sigmoid to 100
around iteration 400 (`iteration` buffer, advanced by `loss()` in training).
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from advdo.dynamics import wrap_angle
from data.batch import PEDESTRIAN, VEHICLE, SceneBatch
from models.base import FixedMapCodes, Prediction, Predictor, encode_map, observed_velocity

TYPE_CODES = {"VEHICLE": VEHICLE, "PEDESTRIAN": PEDESTRIAN}

# Standard deviations of the original nuScenes configuration (ETH/UCY pedestrians use the same values);
# all means are 0 except positions, which are taken relative to the agent's current position.
STANDARDISATION = {
    "VEHICLE": {
        "position": 80.0,
        "velocity": 15.0,
        "acceleration": 4.0,
        "heading": math.pi,
        "heading_rate": 1.0,
    },
    "PEDESTRIAN": {"position": 1.0, "velocity": 2.0, "acceleration": 1.0},
}
STATE_DIMS = {"VEHICLE": 8, "PEDESTRIAN": 6}

LATENT_VALUES = 25
# forward's test-time modes, after the original's `predict(z_mode, gmm_mode, full_dist)`:
PREDICT_MODES = {
    "sample": "z ~ p(z|x), controls sampled (z_mode=False, gmm_mode=False, full_dist=False; best-of-K)",
    "z_mode": "the most likely z for all K, controls sampled (z_mode=True)",
    "gmm_mode": "z ~ p(z|x), control means (gmm_mode=True)",
    "most_likely": "the most likely z and the control means: one trajectory (z_mode=True, gmm_mode=True)",
    "full_dist": "all 25 z decoded per sample, each step's control drawn from the 25-component mixture "
    "weighted by p(z|x) (full_dist=True)",
}
ENC_DIM = 32  # history, edge, edge-influence, future (per direction) and map encodings
DEC_DIM = 128
SMALL_YAW_RATE = 1e-2  # below this the unicycle step uses its first-order expansion in the yaw rate
POSITION_VARIANCE_FLOOR = 1e-4  # m^2, added to predicted position covariances (a stopped unicycle has
# no lateral uncertainty); the per-step log-likelihood clip at 6 dominates long before this floor


def sigmoid_anneal(step: int, start: float, finish: float, center: float, width: float) -> float:
    """The original's annealing schedule: start -> finish along a sigmoid centred at `center`."""
    return start + (finish - start) / (1.0 + math.exp(-(step - center) / width))


# ----------------------------------------------------------------------------------------------------
# Dynamics
# ----------------------------------------------------------------------------------------------------


def single_integrator(p0: Tensor, velocity: Tensor, dt: float) -> Tensor:
    """p0 [..., 2], velocity controls [..., T, 2] -> positions [..., T, 2]."""
    return p0.unsqueeze(-2) + torch.cumsum(velocity, dim=-2) * dt


def unicycle_step(state: Tensor, control: Tensor, dt: float) -> Tensor:
    """Exact unicycle step with (yaw rate, acceleration) held over dt.

    state [..., 4] = (x, y, heading, speed), control [..., 2] = (yaw rate, acceleration) -> next state.
    """
    x, y, phi, v = state.unbind(-1)
    w, a = control.unbind(-1)
    small = w.abs() < SMALL_YAW_RATE
    ws = torch.where(small, torch.ones_like(w), w)
    phi1 = phi + w * dt
    s0, c0, s1, c1 = torch.sin(phi), torch.cos(phi), torch.sin(phi1), torch.cos(phi1)
    ds, dc = s1 - s0, c1 - c0
    x_exact = x + a * dc / ws**2 + v * ds / ws + a * s1 * dt / ws
    y_exact = y - v * dc / ws + a * ds / ws**2 - a * c1 * dt / ws
    # second-order expansion in w of the exact integral, for yaw rates where the exact form cancels badly
    along = v * dt + a * dt**2 / 2
    turn = w * (v * dt**2 / 2 + a * dt**3 / 3)
    bend = w**2 / 2 * (v * dt**3 / 3 + a * dt**4 / 4)
    x_small = x + c0 * along - s0 * turn - c0 * bend
    y_small = y + s0 * along + c0 * turn - s0 * bend
    return torch.stack(
        [torch.where(small, x_small, x_exact), torch.where(small, y_small, y_exact), phi1, v + a * dt], -1
    )


def unicycle_jacobians(state: Tensor, control: Tensor, dt: float) -> tuple[Tensor, Tensor]:
    """Analytic Jacobians of `unicycle_step`: d next / d state [..., 4, 4], d next / d control [..., 4, 2]."""
    _, _, phi, v = state.unbind(-1)
    w, a = control.unbind(-1)
    small = w.abs() < SMALL_YAW_RATE
    ws = torch.where(small, torch.ones_like(w), w)
    phi1 = phi + w * dt
    s0, c0, s1, c1 = torch.sin(phi), torch.cos(phi), torch.sin(phi1), torch.cos(phi1)
    ds, dc = s1 - s0, c1 - c0
    along = v * dt + a * dt**2 / 2
    lever = v * dt**2 / 2 + a * dt**3 / 3
    turn = w * lever
    lever2 = v * dt**3 / 3 + a * dt**4 / 4
    bend = w**2 / 2 * lever2

    def pick(small_value: Tensor, exact_value: Tensor) -> Tensor:
        return torch.where(small, small_value, exact_value)

    dx_dphi = pick(-s0 * along - c0 * turn + s0 * bend, -a * ds / ws**2 + v * dc / ws + a * c1 * dt / ws)
    dy_dphi = pick(c0 * along - s0 * turn - c0 * bend, a * dc / ws**2 + v * ds / ws + a * s1 * dt / ws)
    dx_dv = pick(c0 * dt - s0 * w * dt**2 / 2 - c0 * w**2 * dt**3 / 6, ds / ws)
    dy_dv = pick(s0 * dt + c0 * w * dt**2 / 2 - s0 * w**2 * dt**3 / 6, -dc / ws)
    dx_da = pick(c0 * dt**2 / 2 - s0 * w * dt**3 / 3 - c0 * w**2 * dt**4 / 8, dc / ws**2 + s1 * dt / ws)
    dy_da = pick(s0 * dt**2 / 2 + c0 * w * dt**3 / 3 - s0 * w**2 * dt**4 / 8, ds / ws**2 - c1 * dt / ws)
    dx_dw = pick(
        -s0 * lever - c0 * w * lever2,
        -a * s1 * dt / ws**2
        - 2 * a * dc / ws**3
        + v * c1 * dt / ws
        - v * ds / ws**2
        + a * c1 * dt**2 / ws
        - a * s1 * dt / ws**2,
    )
    dy_dw = pick(
        c0 * lever - s0 * w * lever2,
        v * s1 * dt / ws
        + v * dc / ws**2
        + 2 * a * c1 * dt / ws**2
        - 2 * a * ds / ws**3
        + a * s1 * dt**2 / ws,
    )
    one, zero = torch.ones_like(phi), torch.zeros_like(phi)
    jac_state = torch.stack(
        [
            torch.stack([one, zero, dx_dphi, dx_dv], -1),
            torch.stack([zero, one, dy_dphi, dy_dv], -1),
            torch.stack([zero, zero, one, zero], -1),
            torch.stack([zero, zero, zero, one], -1),
        ],
        -2,
    )
    jac_control = torch.stack(
        [
            torch.stack([dx_dw, dx_da], -1),
            torch.stack([dy_dw, dy_da], -1),
            torch.stack([one * dt, zero], -1),
            torch.stack([zero, one * dt], -1),
        ],
        -2,
    )
    return jac_state, jac_control


def unicycle_rollout(initial: Tensor, controls: Tensor, dt: float) -> Tensor:
    """initial [..., 4], controls [..., T, 2] -> states [..., T, 4] (x, y, heading, speed)."""
    states, state = [], initial
    for t in range(controls.shape[-2]):
        state = unicycle_step(state, controls[..., t, :], dt)
        states.append(state)
    return torch.stack(states, -2)


def unicycle_distribution(initial: Tensor, mean: Tensor, cov: Tensor, dt: float) -> tuple[Tensor, Tensor]:
    """Propagate control Gaussians (mean [..., T, 2], cov [..., T, 2, 2]) through the unicycle.

    Means are integrated; covariances by linearisation, P' = F P F^T + G S G^T, as in the original.
    Returns position means [..., T, 2] and covariances [..., T, 2, 2].
    """
    state = initial
    p = torch.zeros(*initial.shape[:-1], 4, 4, dtype=initial.dtype, device=initial.device)
    means, covs = [], []
    for t in range(mean.shape[-2]):
        jac_state, jac_control = unicycle_jacobians(state, mean[..., t, :], dt)
        p = jac_state @ p @ jac_state.transpose(-1, -2) + jac_control @ cov[
            ..., t, :, :
        ] @ jac_control.transpose(-1, -2)
        state = unicycle_step(state, mean[..., t, :], dt)
        means.append(state[..., :2])
        covs.append(p[..., :2, :2])
    return torch.stack(means, -2), torch.stack(covs, -3)


def sample_bivariate(mean: Tensor, cov: Tensor) -> Tensor:
    """One reparameterised draw from each bivariate normal, mean [..., 2], cov [..., 2, 2] -> [..., 2]
    (the 2x2 Cholesky factor written out)."""
    l00 = cov[..., 0, 0].sqrt()
    l10 = cov[..., 1, 0] / l00
    l11 = (cov[..., 1, 1] - l10**2).clamp_min(0.0).sqrt()
    e0, e1 = torch.randn_like(mean).unbind(-1)
    return mean + torch.stack([l00 * e0, l10 * e0 + l11 * e1], -1)


def gaussian_log_prob(x: Tensor, mean: Tensor, cov: Tensor) -> Tensor:
    """Bivariate normal log density; x, mean [..., 2], cov [..., 2, 2] -> [...]."""
    a = cov[..., 0, 0] + POSITION_VARIANCE_FLOOR
    d = cov[..., 1, 1] + POSITION_VARIANCE_FLOOR
    b = cov[..., 0, 1]
    det = a * d - b * b
    dx, dy = (x - mean).unbind(-1)
    maha = (d * dx * dx - 2 * b * dx * dy + a * dy * dy) / det
    return -math.log(2 * math.pi) - 0.5 * torch.log(det) - 0.5 * maha


# ----------------------------------------------------------------------------------------------------
# Building blocks
# ----------------------------------------------------------------------------------------------------


class MaskedLSTM(nn.Module):
    """LSTM over [M, S, D] that skips unobserved steps (state carried over), so an agent's encoding starts
    at its first observed step, like the original's variable-length sequences. Returns the final (h, c),
    each [M, H]."""

    def __init__(self, input_dim: int, hidden: int) -> None:
        super().__init__()
        self.cell = nn.LSTMCell(input_dim, hidden)

    def forward(
        self, x: Tensor, mask: Tensor, state: tuple[Tensor, Tensor] | None = None, reverse: bool = False
    ) -> tuple[Tensor, Tensor]:
        m = x.shape[0]
        if state is None:
            zeros = x.new_zeros(m, self.cell.hidden_size)
            state = (zeros, zeros)
        h, c = state
        steps = range(x.shape[1] - 1, -1, -1) if reverse else range(x.shape[1])
        for s in steps:
            h_new, c_new = self.cell(x[:, s], (h, c))
            keep = mask[:, s, None]
            h, c = torch.where(keep, h_new, h), torch.where(keep, c_new, c)
        return h, c


class AdditiveAttention(nn.Module):
    """Bahdanau attention over edge-type encodings [M, E, D] with the node history [M, Q] as query."""

    def __init__(self, key_dim: int, query_dim: int) -> None:
        super().__init__()
        self.w_key = nn.Linear(key_dim, key_dim, bias=False)
        self.w_query = nn.Linear(query_dim, key_dim, bias=False)
        self.v = nn.Linear(key_dim, 1, bias=False)

    def forward(self, keys: Tensor, query: Tensor) -> Tensor:
        scores = self.v(torch.tanh(self.w_key(keys) + self.w_query(query)[:, None]))  # [M, E, 1]
        return (torch.softmax(scores, dim=1) * keys).sum(1)


class MapEncoder(nn.Module):
    """The original's vehicle map CNN: conv 3->10->20->10->1 (k 5/5/5/3, s 2/2/1/1), leaky ReLU, linear 32."""

    def __init__(self, patch_px: int = 100, dropout: float = 0.5) -> None:
        super().__init__()
        channels, kernels, strides = [3, 10, 20, 10, 1], [5, 5, 5, 3], [2, 2, 1, 1]
        self.convs = nn.ModuleList(
            nn.Conv2d(channels[i], channels[i + 1], kernels[i], strides[i]) for i in range(4)
        )
        size = patch_px
        for k, s in zip(kernels, strides, strict=True):
            size = (size - k) // s + 1
        self.fc = nn.Linear(size * size, ENC_DIM)
        self.dropout = nn.Dropout(dropout)

    def forward(self, patches: Tensor) -> Tensor:
        """Patches in [0, 1] -> [M, 32]; the CNN sees them in [-1, 1] (original: `map * 2 - 1`)."""
        x = patches * 2 - 1
        for conv in self.convs:
            x = F.leaky_relu(conv(x), 0.2)
        return self.dropout(self.fc(x.flatten(1)))


class NodeTypeModel(nn.Module):
    """The CVAE of one node type: encoders, latent, decoder and dynamics."""

    def __init__(self, node_type: str, neighbour_types: list[str], use_map: bool, fut_len: int) -> None:
        super().__init__()
        self.node_type, self.neighbour_types, self.fut_len = node_type, neighbour_types, fut_len
        sd = STATE_DIMS[node_type]
        self.history = MaskedLSTM(sd, ENC_DIM)
        self.edges = nn.ModuleDict({u: MaskedLSTM(sd + STATE_DIMS[u], ENC_DIM) for u in neighbour_types})
        self.attention = AdditiveAttention(ENC_DIM, ENC_DIM)
        self.map_encoder = MapEncoder() if use_map and node_type == "VEHICLE" else None
        self.x_dim = 2 * ENC_DIM + (ENC_DIM if self.map_encoder is not None else 0)
        self.future_fwd = MaskedLSTM(2, ENC_DIM)
        self.future_bwd = MaskedLSTM(2, ENC_DIM)
        self.future_h0 = nn.Linear(sd, ENC_DIM)
        self.future_c0 = nn.Linear(sd, ENC_DIM)
        self.posterior = nn.Linear(self.x_dim + 4 * ENC_DIM, LATENT_VALUES)  # x and [h_f, h_b, c_f, c_b]
        self.prior_hidden = nn.Linear(self.x_dim, 32)
        self.prior = nn.Linear(32, LATENT_VALUES)
        zx = LATENT_VALUES + self.x_dim
        self.decoder_h0 = nn.Linear(zx, DEC_DIM)
        self.state_action = nn.Linear(sd, 2)
        self.gru = nn.GRUCell(zx + 2, DEC_DIM)
        self.control_mean = nn.Linear(DEC_DIM, 2)
        self.control_log_sigma = nn.Linear(DEC_DIM, 2)
        self.control_corr = nn.Linear(DEC_DIM, 1)
        self.heading_correction = nn.Linear(self.x_dim + 1, 1) if node_type == "VEHICLE" else None
        self.rnn_dropout = nn.Dropout(0.25)
        self.mlp_dropout = nn.Dropout(0.1)

    # --- encoders -------------------------------------------------------------------------------------

    def encode(self, node: dict[str, Tensor]) -> Tensor:
        """Rows of this type -> context x [M, x_dim]."""
        states, mask = node["states"], node["mask"]  # [M, H, sd], [M, H]
        history = self.rnn_dropout(self.history(states, mask)[0])  # [M, 32]
        edge_codes = []
        for u in self.neighbour_types:
            joint = torch.cat([node[f"neighbours_{u}"], states], dim=-1)
            code = self.rnn_dropout(self.edges[u](joint, mask)[0])
            edge_codes.append(code * node[f"has_{u}"][:, None].to(code.dtype))
        influence = self.rnn_dropout(self.attention(torch.stack(edge_codes, dim=1), history))  # [M, 32]
        parts = [influence, history]
        if self.map_encoder is not None:
            parts.append(node["map"])  # the map encoder's codes (Trajectron._map_codes)
        return torch.cat(parts, dim=-1)

    def encode_future(self, node: dict[str, Tensor], future: Tensor, future_mask: Tensor) -> Tensor:
        """Standardised future positions [M, T, 2] -> the final states [h_f, h_b, c_f, c_b] [M, 128] of the
        bi-LSTM (forward state initialised from the present, backward from zeros), as in the original."""
        present = node["present"]
        h0 = (self.future_h0(present), self.future_c0(present))
        h_f, c_f = self.future_fwd(future, future_mask, h0)
        h_b, c_b = self.future_bwd(future, future_mask, reverse=True)
        return self.rnn_dropout(torch.cat([h_f, h_b, c_f, c_b], dim=-1))

    def prior_logits(self, x: Tensor) -> Tensor:
        return self.prior(self.mlp_dropout(torch.relu(self.prior_hidden(x))))

    def posterior_logits(self, x: Tensor, future_code: Tensor) -> Tensor:
        return self.posterior(torch.cat([x, future_code], dim=-1))

    # --- decoder and dynamics ---------------------------------------------------------------------------

    def decode(self, x: Tensor, present: Tensor, z: Tensor, sample: bool) -> tuple[Tensor, Tensor, Tensor]:
        """x [M, X], present [M, sd], one-hot z [M, K, 25] -> control means [M, K, T, 2], covariances
        [M, K, T, 2, 2] and the controls fed back (sampled if `sample`, else the means) [M, K, T, 2]."""
        m, k = z.shape[:2]
        zx = torch.cat([z, x[:, None].expand(-1, k, -1)], dim=-1).reshape(m * k, -1)
        h = self.decoder_h0(zx)
        action = self.state_action(present)[:, None].expand(-1, k, -1).reshape(m * k, 2)
        means, covs, used = [], [], []
        for _ in range(self.fut_len):
            h = self.gru(torch.cat([zx, action], dim=-1), h)
            mean = self.control_mean(h)
            sigma = torch.exp(self.control_log_sigma(h).clamp(-10.0, 10.0))
            corr = torch.tanh(self.control_corr(h)).squeeze(-1)
            off = corr * sigma[:, 0] * sigma[:, 1]
            cov = torch.stack(
                [torch.stack([sigma[:, 0] ** 2, off], -1), torch.stack([off, sigma[:, 1] ** 2], -1)], -2
            )
            action = sample_bivariate(mean, cov) if sample else mean
            means.append(mean)
            covs.append(cov)
            used.append(action)
        shape = (m, k, self.fut_len)
        return (
            torch.stack(means, 1).reshape(*shape, 2),
            torch.stack(covs, 1).reshape(*shape, 2, 2),
            torch.stack(used, 1).reshape(*shape, 2),
        )

    def initial_state(self, x: Tensor, node: dict[str, Tensor]) -> Tensor:
        """Unicycle initial state [M, 4]: current position (relative, so 0), heading, speed."""
        heading = node["heading"]  # [M]
        heading = heading + torch.tanh(self.heading_correction(torch.cat([x, heading[:, None]], -1))).squeeze(
            -1
        )
        zeros = torch.zeros_like(heading)
        return torch.stack([zeros, zeros, heading, node["speed"]], -1)

    def integrate(self, x: Tensor, node: dict[str, Tensor], controls: Tensor, dt: float) -> Tensor:
        """Controls [M, K, T, 2] -> positions relative to the current position [M, K, T, 2]."""
        if self.node_type == "PEDESTRIAN":
            return single_integrator(torch.zeros_like(controls[:, :, 0]), controls, dt)
        initial = self.initial_state(x, node)[:, None].expand(-1, controls.shape[1], -1)
        return unicycle_rollout(initial, controls, dt)[..., :2]

    def integrate_distribution(
        self, x: Tensor, node: dict[str, Tensor], mean: Tensor, cov: Tensor, dt: float
    ) -> tuple[Tensor, Tensor]:
        """Control Gaussians [M, K, T, 2(, 2)] -> relative position Gaussians [M, K, T, 2(, 2)]."""
        if self.node_type == "PEDESTRIAN":
            return single_integrator(torch.zeros_like(mean[:, :, 0]), mean, dt), torch.cumsum(cov, 2) * dt**2
        initial = self.initial_state(x, node)[:, None].expand(-1, mean.shape[1], -1)
        return unicycle_distribution(initial, mean, cov, dt)


# ----------------------------------------------------------------------------------------------------
# Predictor
# ----------------------------------------------------------------------------------------------------


class Trajectron(Predictor):
    """Trajectron++ over SceneBatches.

    `forward(batch, num_samples, mode)`: the modes of PREDICT_MODES (default `predict_mode`, "sample":
    the original's best-of-K protocol); "most_likely" gives one deterministic trajectory (K = 1,
    probability 1), the others K equally weighted samples.
    """

    def __init__(
        self,
        fut_len: int = 12,
        num_samples: int = 5,
        use_map: bool = False,
        node_types: list[str] | tuple[str, ...] = ("VEHICLE", "PEDESTRIAN"),
        attention_radius: dict[str, dict[str, float]] | None = None,
        map_lr: float = 8e-4,
        log_likelihood_clip: float = 6.0,
        kl_floor: float = 0.07,
        kl_weight: float = 100.0,
        kl_crossover: float = 400.0,
        predict_mode: str = "sample",
    ) -> None:
        super().__init__()
        if predict_mode not in PREDICT_MODES:
            raise ValueError(f"model.predict_mode must be one of {list(PREDICT_MODES)}, got {predict_mode!r}")
        self.predict_mode = predict_mode
        node_types = list(node_types)
        unknown = [t for t in node_types if t not in TYPE_CODES]
        if not node_types or unknown:
            raise ValueError(
                f"model.node_types must be a non-empty subset of {list(TYPE_CODES)}, got {node_types}"
            )
        radius = attention_radius or {
            "VEHICLE": {"VEHICLE": 30.0, "PEDESTRIAN": 20.0},
            "PEDESTRIAN": {"VEHICLE": 20.0, "PEDESTRIAN": 10.0},
        }
        self.radius = {}
        for t in node_types:
            for u in node_types:
                try:
                    self.radius[t, u] = float(radius[t][u])
                except KeyError as err:
                    raise ValueError(f"model.attention_radius.{t}.{u} is missing") from err
        self.fut_len, self.default_num_samples = fut_len, num_samples
        self.node_types, self.use_map, self.map_lr = node_types, use_map, map_lr
        self.log_likelihood_clip, self.kl_floor = log_likelihood_clip, kl_floor
        self.kl_weight, self.kl_crossover = kl_weight, kl_crossover
        self.models = nn.ModuleDict({t: NodeTypeModel(t, node_types, use_map, fut_len) for t in node_types})
        self.register_buffer("iteration", torch.zeros((), dtype=torch.long))
        self._fixed_maps: dict[str, FixedMapCodes] = {}

    # --- schedules and optimiser groups --------------------------------------------------------------------

    def current_kl_weight(self) -> float:
        """Sigmoid from 0 to `kl_weight` centred at `kl_crossover`, width kl_crossover / 4 (original)."""
        return sigmoid_anneal(
            int(self.iteration), 0.0, self.kl_weight, self.kl_crossover, self.kl_crossover / 4
        )

    def current_logit_clip(self) -> float:
        """Latent logit clip annealed from 0.05 to 5 around iteration 300 (width 60), as in the original."""
        return sigmoid_anneal(int(self.iteration), 0.05, 5.0, 300.0, 60.0)

    def clip_logits(self, logits: Tensor) -> Tensor:
        """Mean-centred latent logits, clipped (annealed clip) in training mode only, as in the original."""
        centred = logits - logits.mean(-1, keepdim=True)
        if not self.training:
            return centred
        c = self.current_logit_clip()
        return centred.clamp(-c, c)

    def param_groups(self, lr: float) -> list[dict]:
        """The map encoder gets its own learning rate (`model.map_lr`), everything else `lr`."""
        map_params = [
            p for m in self.models.values() if m.map_encoder is not None for p in m.map_encoder.parameters()
        ]
        ids = {id(p) for p in map_params}
        groups = [{"params": [p for p in self.parameters() if id(p) not in ids], "lr": lr}]
        if map_params:
            groups.append({"params": map_params, "lr": self.map_lr})
        return groups

    # --- features ----------------------------------------------------------------------------------------

    def _check(self, batch: SceneBatch) -> None:
        codes = torch.tensor([TYPE_CODES[t] for t in self.node_types], device=batch.device)
        known = (batch.agent_type[..., None] == codes).any(-1)
        if bool((batch.agent_mask & ~known).any()):
            present = sorted(set(batch.agent_type[batch.agent_mask].tolist()))
            raise ValueError(f"batch has agent types {present} but model.node_types is {self.node_types}")
        if self.use_map and batch.maps is None:
            raise ValueError("model.use_map=true but the batch has no maps (data.has_maps=false?)")

    def _features(self, batch: SceneBatch, rows: Tensor, node_type: str) -> dict[str, Tensor]:
        """Standardised inputs of the rows [M] (flat indices b * N + n) of one node type."""
        b, n, h, _ = batch.hist.shape
        mask = batch.hist_mask
        observed = mask.unsqueeze(-1).to(batch.hist.dtype)
        vel = observed_velocity(batch)  # [B, N, H, 2]
        vel_ok = torch.cat([torch.zeros_like(mask[:, :, :1]), mask[:, :, 1:] & mask[:, :, :-1]], dim=2)
        acc_ok = torch.cat([torch.zeros_like(vel_ok[:, :, :1]), vel_ok[:, :, 1:] & vel_ok[:, :, :-1]], dim=2)
        acc = torch.diff(vel, dim=2, prepend=vel[:, :, :1]) / batch.dt * acc_ok.unsqueeze(-1)
        heading = wrap_angle(batch.heading)
        rate = wrap_angle(torch.diff(batch.heading, dim=2, prepend=batch.heading[:, :, :1])) / batch.dt
        rate = rate * vel_ok

        def motion(u: str) -> Tensor:
            """Velocity, acceleration (and heading, heading rate) of every agent, standardised as type u."""
            std = STANDARDISATION[u]
            parts = [vel / std["velocity"], acc / std["acceleration"]]
            if u == "VEHICLE":
                parts += [(heading / std["heading"])[..., None], (rate / std["heading_rate"])[..., None]]
            return torch.cat(parts, -1) * observed  # [B, N, H, d_u - 2]

        current = batch.current  # [B, N, 2]
        rel = (batch.hist - current[:, :, None]) * observed
        states = torch.cat([rel / self.radius[node_type, node_type], motion(node_type)], -1)  # [B, N, H, sd]
        node = {"states": states.reshape(b * n, h, -1)[rows], "mask": mask.reshape(b * n, h)[rows]}
        node["present"] = node["states"][:, -1]
        node["heading"] = batch.heading[:, :, -1].reshape(-1)[rows]
        node["speed"] = vel[:, :, -1].norm(dim=-1).reshape(-1)[rows]

        # neighbours: within the edge type's radius at the current frame, both observed there, not self
        present_now = batch.agent_mask & mask[:, :, -1]
        dist = (current.detach()[:, :, None] - current.detach()[:, None]).norm(dim=-1)  # [B, N, N]
        not_self = ~torch.eye(n, dtype=torch.bool, device=batch.device)
        for u in self.node_types:
            near = dist <= self.radius[node_type, u]
            adj = (
                near
                & not_self
                & present_now[:, :, None]
                & (present_now & (batch.agent_type == TYPE_CODES[u]))[:, None]
            )
            adj = adj.to(batch.hist.dtype)
            # sum_j adj_ij [(p_j(s) - p_i) / r, motion_j(s) - motion_i] with unobserved steps of j
            # contributing zeros; as in the original, the node's current state is subtracted on the
            # dimensions both types share (velocity, acceleration; vehicle-vehicle also heading, rate)
            shared = min(STATE_DIMS[u], STATE_DIMS[node_type]) - 2
            own = F.pad(motion(u)[:, :, -1, :shared], (0, STATE_DIMS[u] - 2 - shared))  # [B, N, d_u - 2]
            gathered = torch.cat([batch.hist * observed, observed, motion(u)], -1)  # [B, N, H, 3 + d_u - 2]
            summed = torch.einsum("bij,bjsd->bisd", adj, gathered)
            count = summed[..., 2:3]  # observed neighbours per step
            pos = (summed[..., :2] - count * current[:, :, None]) / self.radius[node_type, u]
            rel_motion = summed[..., 3:] - count * own[:, :, None]
            nbr = torch.cat([pos, rel_motion], -1) * observed  # only where the node itself is observed
            node[f"neighbours_{u}"] = nbr.reshape(b * n, h, -1)[rows]
            node[f"has_{u}"] = (adj.sum(-1) > 0).reshape(-1)[rows]
        if self.models[node_type].map_encoder is not None:
            node["map"] = self._map_codes(batch, node_type).reshape(b * n, -1)[rows]
        return node

    def _map_codes(self, batch: SceneBatch, node_type: str) -> Tensor:
        """Map encoder codes [B, N, 32] of the type's agents present now (0 elsewhere; `encode_map`)."""
        encoder = self.models[node_type].map_encoder
        fixed = self._fixed_maps.get(node_type)
        return encode_map(batch, self._present(batch, node_type), encoder, ENC_DIM, fixed, self.training)

    @contextlib.contextmanager
    def varying_agents(self, batch: SceneBatch, varying: Tensor) -> Iterator[None]:
        """Encode the map once for the agents that stay fixed (`Predictor.varying_agents`): patch cropping
        and the map CNN are about three quarters of a forward with maps, and an attack moves one agent."""
        if not self.use_map or batch.maps is None or self.training:
            yield
            return
        with torch.no_grad():
            for node_type, model in self.models.items():
                if model.map_encoder is not None:
                    keep = self._present(batch, node_type)
                    codes = self._map_codes(batch, node_type)
                    self._fixed_maps[node_type] = FixedMapCodes(batch.maps.image, codes, varying & keep)
        try:
            yield
        finally:
            self._fixed_maps = {}

    def _present(self, batch: SceneBatch, node_type: str) -> Tensor:
        """[B, N] real agents of one type observed at the current frame."""
        return batch.agent_mask & batch.hist_mask[:, :, -1] & (batch.agent_type == TYPE_CODES[node_type])

    def _rows(self, batch: SceneBatch, node_type: str, extra: Tensor | None = None) -> Tensor:
        """Flat indices of real agents of one type observed at the current frame (and `extra`)."""
        keep = self._present(batch, node_type)
        if extra is not None:
            keep = keep & extra
        return keep.reshape(-1).nonzero().squeeze(-1)

    # --- prediction --------------------------------------------------------------------------------------

    def forward(
        self, batch: SceneBatch, num_samples: int | None = None, mode: str | None = None
    ) -> Prediction:
        """K trajectories per agent [B, N, K, T, 2] under `mode` (default `model.predict_mode`, see
        PREDICT_MODES): the sampled controls are fed back to the decoder, and the output integrates a
        fresh draw of the per-step control Gaussians (or their means), as the original's `predict`."""
        mode = self.predict_mode if mode is None else mode
        if mode not in PREDICT_MODES:
            raise ValueError(f"Trajectron mode must be one of {list(PREDICT_MODES)}, got {mode!r}")
        self._check(batch)
        k = 1 if mode == "most_likely" else (num_samples or self.default_num_samples)
        b, n = batch.agent_mask.shape
        # agents that are not predicted stay at their current position
        out = batch.current.reshape(b * n, 1, 1, 2).expand(-1, k, self.fut_len, -1)
        for node_type, model in self.models.items():
            rows = self._rows(batch, node_type)
            if rows.numel() == 0:
                continue
            node = self._features(batch, rows, node_type)
            x = model.encode(node)
            controls = self._output_controls(model, x, node, k, mode)  # [M, K, T, 2]
            rel = model.integrate(x, node, controls, batch.dt)  # [M, K, T, 2]
            positions = rel + batch.current.reshape(b * n, 1, 1, 2)[rows]
            out = out.index_copy(0, rows, positions)
        samples = out.reshape(b, n, k, self.fut_len, 2)
        probs = torch.full((b, n, k), 1.0 / k, dtype=samples.dtype, device=samples.device)
        return Prediction(samples=samples, probs=probs)

    def _output_controls(
        self, model: NodeTypeModel, x: Tensor, node: dict[str, Tensor], k: int, mode: str
    ) -> Tensor:
        """The K control sequences [M, K, T, 2] that `forward` integrates, per PREDICT_MODES."""
        logits = self.clip_logits(model.prior_logits(x))  # [M, 25]
        m = x.shape[0]
        if mode == "full_dist":
            # every latent value decoded for every sample; each step draws its component from p(z|x)
            z = torch.eye(LATENT_VALUES, dtype=x.dtype, device=x.device).repeat(k, 1).expand(m, -1, -1)
            mean, cov, _ = model.decode(x, node["present"], z, sample=True)  # [M, K * 25, T, 2(, 2)]
            mean = mean.reshape(m, k, LATENT_VALUES, self.fut_len, 2)
            cov = cov.reshape(m, k, LATENT_VALUES, self.fut_len, 2, 2)
            probs = torch.softmax(logits, -1)[:, None].expand(-1, k * self.fut_len, -1)
            probs = probs.reshape(-1, LATENT_VALUES)
            component = torch.multinomial(probs, 1).reshape(m, k, 1, self.fut_len)  # [M, K, 1, T]
            pick = component[..., None].expand(-1, -1, -1, -1, 2)
            mean = mean.gather(2, pick).squeeze(2)
            cov = cov.gather(2, pick[..., None].expand(-1, -1, -1, -1, 2, 2)).squeeze(2)
            return sample_bivariate(mean, cov)
        if mode in ("sample", "gmm_mode"):
            z_index = torch.multinomial(torch.softmax(logits, -1), k, replacement=True)  # [M, K]
        else:
            z_index = logits.argmax(-1, keepdim=True).expand(-1, k)
        z = F.one_hot(z_index, LATENT_VALUES).to(x.dtype)
        gaussian_means = mode in ("gmm_mode", "most_likely")
        mean, cov, _ = model.decode(x, node["present"], z, sample=not gaussian_means)
        return mean if gaussian_means else sample_bivariate(mean, cov)

    # --- training ----------------------------------------------------------------------------------------

    def loss(self, batch: SceneBatch) -> dict[str, Tensor]:
        self._check(batch)
        if batch.fut_len != self.fut_len:
            raise ValueError(f"model.fut_len={self.fut_len} but the batch has {batch.fut_len} future steps")
        b, n = batch.agent_mask.shape
        kl_weight = self.current_kl_weight()
        terms = {"nll": [], "kl": [], "mi": []}
        # zero that still reaches every parameter, for batches with nothing to train on
        total = sum(0.0 * p.sum() for p in self.parameters())
        for node_type, model in self.models.items():
            rows = self._rows(batch, node_type, batch.fut_mask.any(-1))
            if rows.numel() == 0:
                continue
            node = self._features(batch, rows, node_type)
            x = model.encode(node)
            target = (batch.fut - batch.current[:, :, None]).reshape(b * n, self.fut_len, 2)[
                rows
            ]  # [M, T, 2]
            fut_mask = batch.fut_mask.reshape(b * n, self.fut_len)[rows]
            future = target / STANDARDISATION[node_type]["position"] * fut_mask[..., None]
            q_logits = self.clip_logits(
                model.posterior_logits(x, model.encode_future(node, future, fut_mask))
            )
            p_logits = self.clip_logits(model.prior_logits(x))
            log_q, log_p = torch.log_softmax(q_logits, -1), torch.log_softmax(p_logits, -1)

            # every latent value, decoded and integrated: [M, 25, T, 2(, 2)]
            z = torch.eye(LATENT_VALUES, dtype=x.dtype, device=x.device).expand(x.shape[0], -1, -1)
            mean, cov, _ = model.decode(x, node["present"], z, sample=True)
            pos_mean, pos_cov = model.integrate_distribution(x, node, mean, cov, batch.dt)
            log_lik = gaussian_log_prob(target[:, None], pos_mean, pos_cov)  # [M, 25, T]
            per_step = torch.logsumexp(log_q[..., None] + log_lik, dim=1).clamp(max=self.log_likelihood_clip)
            log_likelihood = (per_step * fut_mask).sum(-1).mean()

            q = log_q.exp()
            kl = (q * (log_q - log_p)).sum(-1).mean().clamp(min=self.kl_floor)
            p = log_p.exp()
            mean_p = p.mean(0)
            mi = -(mean_p * torch.log(mean_p.clamp_min(1e-12))).sum() + (p * log_p).sum(-1).mean()
            total = total - (log_likelihood - kl_weight * kl + mi)
            terms["nll"].append(-log_likelihood.detach())
            terms["kl"].append(kl.detach())
            terms["mi"].append(mi.detach())
        if self.training:
            self.iteration += 1
        out = {"loss": total, "kl_weight": total.new_tensor(kl_weight)}
        for name, values in terms.items():
            out[name] = torch.stack(values).sum() if values else total.detach()
        return out

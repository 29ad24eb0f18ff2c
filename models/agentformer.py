"""AgentFormer (Yuan et al., ICCV 2021), batched over scenes.

Layer by layer as in the paper and its nuScenes configuration: tokens are (time, agent) pairs laid out
time-major; agent-aware attention uses separate query/key projections for same-agent and other-agent
pairs and shared values; a sinusoidal time encoding is concatenated and projected; post-norm layers.
A context encoder reads the history, a future encoder (cross-attending the context) gives the posterior
q(z|X, Y), a linear layer on each agent's pooled context gives the learned prior p(z|X) over a per-agent
32-d Gaussian latent, and an autoregressive decoder with block-causal self-attention predicts each
future position as an offset from the agent's current position. The map variant encodes an agent-centric,
heading-rotated raster patch with the AgentFormer map CNN.

Batching: B scenes with different agent counts are padded to N agents; key-padding masks are folded into
every agent-aware attention, so padded agents never influence real ones. The decoder keeps an exact KV
cache (under the block-causal mask earlier tokens never depend on later ones), in training too.

Coordinates: positions relative to the scene origin (mean of the real agents' current positions) divided
by `traj_scale` (10, as in the original); velocities are per-step differences in those units.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from data.batch import SceneBatch
from models.base import FixedMapCodes, Prediction, Predictor, encode_map


def _heads(x: Tensor, nhead: int) -> Tensor:
    """[..., L, D] -> [..., h, L, D / h]."""
    *lead, length, dim = x.shape
    return x.reshape(*lead, length, nhead, dim // nhead).transpose(-2, -3)


class AgentAwareAttention(nn.Module):
    """logits = M * Q_self K_self^T + (1 - M) * Q K^T (M: same agent), masked, softmax, shared V."""

    def __init__(self, d_model: int, nhead: int, dropout: float) -> None:
        super().__init__()
        if d_model % nhead:
            raise ValueError(f"model.d_model ({d_model}) must be divisible by model.nhead ({nhead})")
        self.nhead = nhead
        self.q_proj = nn.Linear(d_model, d_model)
        self.k_proj = nn.Linear(d_model, d_model)
        self.v_proj = nn.Linear(d_model, d_model)
        self.q_self_proj = nn.Linear(d_model, d_model)
        self.k_self_proj = nn.Linear(d_model, d_model)
        self.out_proj = nn.Linear(d_model, d_model)
        self.dropout = nn.Dropout(dropout)
        # the original initialises its stacked in-projections [3D, D] (Q, K, V) and [2D, D] (Q_self,
        # K_self) with one xavier_uniform_ each: the fan counts the stack, not one projection
        stacks = ((self.q_proj, self.k_proj, self.v_proj), (self.q_self_proj, self.k_self_proj))
        for stack in stacks:
            weight = torch.empty(len(stack) * d_model, d_model)
            nn.init.xavier_uniform_(weight)
            for lin, part in zip(stack, weight.chunk(len(stack)), strict=True):
                with torch.no_grad():
                    lin.weight.copy_(part)
                nn.init.zeros_(lin.bias)
        nn.init.zeros_(self.out_proj.bias)

    def keys(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Key-side projections (K, K_self, V), each [..., h, L, D / h]; cacheable."""
        return (
            _heads(self.k_proj(x), self.nhead),
            _heads(self.k_self_proj(x), self.nhead),
            _heads(self.v_proj(x), self.nhead),
        )

    def forward(
        self, x: Tensor, keys: tuple[Tensor, Tensor, Tensor], same_agent: Tensor, allowed: Tensor
    ) -> Tensor:
        """x [..., Lq, D]; keys from `keys()` (leading dims broadcastable); same_agent [Lq, Lk] bool;
        allowed bool broadcastable to [..., h, Lq, Lk] (key padding and causality)."""
        k, k_self, v = keys
        scale = (x.shape[-1] // self.nhead) ** -0.5
        q = _heads(self.q_proj(x), self.nhead) * scale
        q_self = _heads(self.q_self_proj(x), self.nhead) * scale
        logits = torch.where(same_agent, q_self @ k_self.transpose(-1, -2), q @ k.transpose(-1, -2))
        # a finite fill keeps rows without any allowed key (only padding queries) NaN-free
        logits = logits.masked_fill(~allowed, torch.finfo(logits.dtype).min)
        attn = self.dropout(torch.softmax(logits, dim=-1))
        out = (attn @ v).transpose(-2, -3)
        return self.out_proj(out.reshape(*out.shape[:-2], -1))


class FeedForward(nn.Sequential):
    def __init__(self, d_model: int, ff_dim: int, dropout: float) -> None:
        super().__init__(
            nn.Linear(d_model, ff_dim), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ff_dim, d_model)
        )


class EncoderLayer(nn.Module):
    """Post-norm: agent-aware self-attention, then FFN."""

    def __init__(self, d_model: int, nhead: int, ff_dim: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = AgentAwareAttention(d_model, nhead, dropout)
        self.ffn = FeedForward(d_model, ff_dim, dropout)
        self.norm1, self.norm2 = nn.LayerNorm(d_model), nn.LayerNorm(d_model)
        self.drop1, self.drop2 = nn.Dropout(dropout), nn.Dropout(dropout)

    def forward(self, x: Tensor, same_agent: Tensor, allowed: Tensor) -> Tensor:
        x = self.norm1(x + self.drop1(self.self_attn(x, self.self_attn.keys(x), same_agent, allowed)))
        return self.norm2(x + self.drop2(self.ffn(x)))


class DecoderLayer(nn.Module):
    """Post-norm: agent-aware self-attention, agent-aware cross-attention to the context, FFN.

    The caller passes the self-attention keys so that the autoregressive decoder can cache them.
    """

    def __init__(self, d_model: int, nhead: int, ff_dim: int, dropout: float) -> None:
        super().__init__()
        self.self_attn = AgentAwareAttention(d_model, nhead, dropout)
        self.cross_attn = AgentAwareAttention(d_model, nhead, dropout)
        self.ffn = FeedForward(d_model, ff_dim, dropout)
        self.norm1, self.norm2, self.norm3 = (
            nn.LayerNorm(d_model),
            nn.LayerNorm(d_model),
            nn.LayerNorm(d_model),
        )
        self.drop1, self.drop2, self.drop3 = nn.Dropout(dropout), nn.Dropout(dropout), nn.Dropout(dropout)

    def forward(
        self,
        x: Tensor,
        self_keys: tuple[Tensor, Tensor, Tensor],
        self_same: Tensor,
        self_allowed: Tensor,
        mem_keys: tuple[Tensor, Tensor, Tensor],
        mem_same: Tensor,
        mem_allowed: Tensor,
    ) -> Tensor:
        x = self.norm1(x + self.drop1(self.self_attn(x, self_keys, self_same, self_allowed)))
        x = self.norm2(x + self.drop2(self.cross_attn(x, mem_keys, mem_same, mem_allowed)))
        return self.norm3(x + self.drop3(self.ffn(x)))


class TimeEncoding(nn.Module):
    """Sinusoidal encoding of each token's time index, concatenated to the token and projected back."""

    def __init__(self, d_model: int, dropout: float, max_len: int = 200) -> None:
        super().__init__()
        pos = torch.arange(max_len, dtype=torch.float32)[:, None]
        div = torch.exp(torch.arange(0, d_model, 2, dtype=torch.float32) * (-math.log(10000.0) / d_model))
        pe = torch.zeros(max_len, d_model)
        pe[:, 0::2] = torch.sin(pos * div)
        pe[:, 1::2] = torch.cos(pos * div)
        self.register_buffer("pe", pe, persistent=False)
        self.fc = nn.Linear(2 * d_model, d_model)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x: Tensor, times: Tensor | int) -> Tensor:
        """x [..., L, D]; times [L] long (or one int for all tokens)."""
        pe = self.pe[times].to(x.dtype).expand_as(x)
        return self.dropout(self.fc(torch.cat([x, pe], dim=-1)))


class MapCNN(nn.Module):
    """AgentFormer's map CNN: conv 3->32 k5 s2, 32->32 k5 s2, 32->32 k5 s1, 32->1 k3 s1, LeakyReLU(0.2),
    flatten -> FC; input rescaled from [0, 1] to [-1, 1] ("normalize" in the original)."""

    def __init__(self, patch_px: int = 100, out_dim: int = 32) -> None:
        super().__init__()
        spec = [(3, 32, 5, 2), (32, 32, 5, 2), (32, 32, 5, 1), (32, 1, 3, 1)]
        self.convs = nn.ModuleList(nn.Conv2d(i, o, k, stride=s) for i, o, k, s in spec)
        side = patch_px
        for _, _, k, s in spec:
            side = (side - k) // s + 1
        self.fc = nn.Linear(side * side, out_dim)

    def forward(self, patches: Tensor) -> Tensor:
        """[M, 3, P, P] in [0, 1] -> [M, out_dim]."""
        # channels-last input: oneDNN runs these convolutions faster on CPU (same result up to rounding)
        x = (patches * 2.0 - 1.0).contiguous(memory_format=torch.channels_last)
        for conv in self.convs:
            x = F.leaky_relu(conv(x), 0.2)
        return self.fc(x.flatten(1))


def mlp(in_dim: int, dims: list[int], act: type[nn.Module]) -> tuple[nn.Sequential, int]:
    layers: list[nn.Module] = []
    for d in dims:
        layers += [nn.Linear(in_dim, d), act()]
        in_dim = d
    return nn.Sequential(*layers), in_dim


def gaussian_kl(q_mu: Tensor, q_logvar: Tensor, p_mu: Tensor, p_logvar: Tensor) -> Tensor:
    """Elementwise KL(N(q_mu, e^q_logvar) || N(p_mu, e^p_logvar))."""
    return 0.5 * (p_logvar - q_logvar + (q_logvar.exp() + (q_mu - p_mu) ** 2) / p_logvar.exp() - 1.0)


def per_scene_mean(values: Tensor, agents: Tensor) -> Tensor:
    """[B, N] per-agent values -> [B] mean over each scene's loss agents (0 for scenes without any)."""
    count = agents.sum(1).clamp_min(1).to(values.dtype)
    return torch.where(agents, values, torch.zeros_like(values)).sum(1) / count


def scene_average(per_scene: Tensor, agents: Tensor) -> Tensor:
    """Mean over scenes that have at least one loss agent."""
    has = agents.any(1)
    return torch.where(has, per_scene, torch.zeros_like(per_scene)).sum() / has.sum().clamp_min(1)


def clamped_scene_kl(
    q_mu: Tensor, q_logvar: Tensor, p_mu: Tensor, p_logvar: Tensor, agents: Tensor, min_clip: float
) -> Tensor:
    """KL summed over latent dims, averaged over each scene's agents, free bits clamped per scene.

    q/p tensors [B, N, ..., z]; agents [B, N] bool. The original normalises by the agent count of its one
    scene and clamps; clamping the batch mean instead would let one scene's KL hide another's collapse.
    """
    kl = gaussian_kl(q_mu, q_logvar, p_mu, p_logvar).flatten(2).sum(-1)  # [B, N]
    return scene_average(per_scene_mean(kl, agents).clamp_min(min_clip), agents)


def _fill_from_later(x: Tensor, mask: Tensor) -> Tensor:
    """Missing history steps take the next observed position (the original's preprocessing); [B,N,H,2]."""
    h = x.shape[2]
    steps = torch.arange(h, device=x.device)
    idx = torch.where(mask, steps, torch.full_like(steps, h - 1))
    idx = idx.flip(-1).cummin(-1).values.flip(-1)
    return torch.gather(x, 2, idx[..., None].expand(*idx.shape, 2))


def _fill_from_earlier(x: Tensor, mask: Tensor, current: Tensor) -> Tensor:
    """Missing future steps repeat the previous known position (the current one before the first)."""
    steps = torch.arange(x.shape[2], device=x.device)
    idx = torch.where(mask, steps, torch.full_like(steps, -1)).cummax(-1).values
    filled = torch.gather(x, 2, idx.clamp_min(0)[..., None].expand(*idx.shape, 2))
    return torch.where((idx >= 0)[..., None], filled, current[:, :, None])


def _rotate(points: Tensor, theta: Tensor) -> Tensor:
    """Rotate [B, ..., 2] by theta [B] about the origin."""
    shape = (theta.shape[0],) + (1,) * (points.dim() - 2)
    c, s = torch.cos(theta).view(shape), torch.sin(theta).view(shape)
    return torch.stack([c * points[..., 0] - s * points[..., 1], s * points[..., 0] + c * points[..., 1]], -1)


@dataclass
class AgentContext:
    """What the decoder and the latent heads need, per batch (all scene-normalised, /traj_scale)."""

    memory: Tensor  # [B, H*N, D] context-encoder tokens, time-major
    agent_context: Tensor  # [B, N, D] mean over time of each agent's tokens
    static: Tensor  # [B, N, S] per-agent decoder inputs besides position and z (heading vector, map code)
    current: Tensor  # [B, N, 2] current positions
    origin: Tensor  # [B, 2] scene origin (metres, batch frame)
    agent_mask: Tensor  # [B, N]


class AgentFormer(Predictor):
    """Stage-1 AgentFormer CVAE; samples K futures per agent from the learned prior."""

    def __init__(
        self,
        fut_len: int = 12,
        num_samples: int = 5,
        use_map: bool = False,
        use_heading: bool = True,
        d_model: int = 256,
        ff_dim: int = 512,
        nhead: int = 8,
        num_layers: int = 2,
        dropout: float = 0.1,
        z_dim: int = 32,
        dec_mlp: tuple[int, ...] | list[int] = (512, 256),
        map_dim: int = 32,
        map_patch_px: int = 100,
        traj_scale: float = 10.0,
        scene_orig_all_past: bool = False,
        kl_clip: float = 2.0,
        rotate_scenes: bool = True,
        ar_detach: bool = True,
    ) -> None:
        super().__init__()
        self.fut_len = fut_len
        self.default_num_samples = num_samples
        self.use_map = use_map
        self.use_heading = use_heading
        self.z_dim = z_dim
        self.traj_scale = traj_scale
        self.scene_orig_all_past = scene_orig_all_past
        self.kl_clip = kl_clip
        self.rotate_scenes = rotate_scenes
        self.ar_detach = ar_detach
        self.map_patch_px = map_patch_px
        self._fixed_map: FixedMapCodes | None = None

        static_dim = (2 if use_heading else 0) + (map_dim if use_map else 0)
        self.map_cnn = MapCNN(map_patch_px, map_dim) if use_map else None
        # context encoder: (position, velocity, heading, map) tokens
        self.ctx_in = nn.Linear(4 + static_dim, d_model)
        self.ctx_time = TimeEncoding(d_model, dropout)
        self.ctx_layers = nn.ModuleList(
            EncoderLayer(d_model, nhead, ff_dim, dropout) for _ in range(num_layers)
        )
        # future encoder (posterior q(z | X, Y)): future tokens cross-attending the context
        self.fut_in = nn.Linear(4 + static_dim, d_model)
        self.fut_time = TimeEncoding(d_model, dropout)
        self.fut_layers = nn.ModuleList(
            DecoderLayer(d_model, nhead, ff_dim, dropout) for _ in range(num_layers)
        )
        self.q_z_net = nn.Linear(d_model, 2 * z_dim)
        # learned prior p(z | X)
        self.p_z_net = nn.Linear(d_model, 2 * z_dim)
        # autoregressive decoder: (last position, z, heading, map) tokens -> offset from the current position
        self.dec_in = nn.Linear(2 + z_dim + static_dim, d_model)
        self.dec_time = TimeEncoding(d_model, dropout)
        self.dec_layers = nn.ModuleList(
            DecoderLayer(d_model, nhead, ff_dim, dropout) for _ in range(num_layers)
        )
        self.dec_mlp, mlp_out = mlp(d_model, list(dec_mlp), nn.ReLU)
        self.dec_out = nn.Linear(mlp_out, 2)
        # the original's `initialize_weights`: N(0, 0.01) for the latent heads, the decoder MLP and its output
        for lin in (self.q_z_net, self.p_z_net, *self.dec_mlp.modules(), self.dec_out):
            if isinstance(lin, nn.Linear):
                nn.init.normal_(lin.weight, 0.0, 0.01)
                nn.init.zeros_(lin.bias)

    # ----------------------------------------------------------------- inputs
    def _inputs(self, batch: SceneBatch, theta: Tensor | None) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Scene-normalised history [B,N,H,2], current heading [B,N], static features, origin [B,2].

        Map patches are cropped from the unrotated batch: they are agent-centric and heading-aligned, so a
        scene rotation (which turns positions and headings together) leaves them unchanged.
        """
        hist = _fill_from_later(batch.hist, batch.hist_mask)
        mask = batch.agent_mask
        weights = mask.to(hist.dtype)[..., None]
        if self.scene_orig_all_past:  # the mean over every agent's (filled) history, as the original's option
            origin = (hist * weights[..., None]).sum((1, 2)) / (weights.sum(1) * hist.shape[2]).clamp_min(1.0)
        else:  # the mean of the current positions
            origin = (hist[:, :, -1] * weights).sum(1) / weights.sum(1).clamp_min(1.0)  # [B, 2]
        pos = (hist - origin[:, None, None]) / self.traj_scale
        heading = batch.heading[:, :, -1]
        static = []
        if theta is not None:
            pos = _rotate(pos, theta)
            heading = heading + theta[:, None]
        if self.use_heading:
            static.append(torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1))
        if self.map_cnn is not None:
            if batch.maps is None:
                raise ValueError("model.use_map=true but the batch has no maps (data.has_maps=false?)")
            static.append(self._map_codes(batch, mask))
        static_t = torch.cat(static, dim=-1) if static else pos.new_zeros(*mask.shape, 0)
        return pos, heading, static_t, origin

    def _map_codes(self, batch: SceneBatch, mask: Tensor) -> Tensor:
        """Map CNN codes [B, N, map_dim] of the agents in `mask` (0 elsewhere; `encode_map`)."""
        out_dim = self.map_cnn.fc.out_features
        return encode_map(
            batch, mask, self.map_cnn, out_dim, self._fixed_map, self.training, size_px=self.map_patch_px
        )

    @contextlib.contextmanager
    def varying_agents(self, batch: SceneBatch, varying: Tensor) -> Iterator[None]:
        """Encode the map once for the agents that stay fixed (`Predictor.varying_agents`): the map CNN is
        most of the small preset's forward, and an attack moves one agent per scene."""
        if self.map_cnn is None or batch.maps is None or self.training:
            yield
            return
        with torch.no_grad():
            codes = self._map_codes(batch, batch.agent_mask)
        self._fixed_map = FixedMapCodes(batch.maps.image, codes, varying & batch.agent_mask)
        try:
            yield
        finally:
            self._fixed_map = None

    def future_targets(self, batch: SceneBatch, origin: Tensor, theta: Tensor | None) -> Tensor:
        """Scene-normalised (and rotated) ground-truth future [B, N, T, 2]."""
        fut = (batch.fut - origin[:, None, None]) / self.traj_scale
        return _rotate(fut, theta) if theta is not None else fut

    # ----------------------------------------------------------------- encoders
    def _encode(self, batch: SceneBatch, theta: Tensor | None) -> AgentContext:
        pos, _, static, origin = self._inputs(batch, theta)
        b, n, h, _ = pos.shape
        vel = pos[:, :, 1:] - pos[:, :, :-1]
        vel = torch.cat([vel[:, :, :1], vel], dim=2)  # the original repeats the first velocity
        feats = torch.cat([pos, vel, static[:, :, None].expand(-1, -1, h, -1)], dim=-1)
        tokens = feats.transpose(1, 2).reshape(b, h * n, -1)  # [B, H*N, F], time-major
        agents = torch.arange(h * n, device=pos.device) % n
        times = torch.arange(h, device=pos.device).repeat_interleave(n)
        x = self.ctx_time(self.ctx_in(tokens), times)
        same = agents[:, None] == agents[None, :]
        allowed = batch.agent_mask.repeat(1, h)[:, None, None, :]  # [B, 1, 1, H*N]
        for layer in self.ctx_layers:
            x = layer(x, same, allowed)
        agent_context = x.reshape(b, h, n, -1).mean(1)
        return AgentContext(x, agent_context, static, pos[:, :, -1], origin, batch.agent_mask)

    def context(self, batch: SceneBatch) -> AgentContext:
        """Encode the observed scene (no augmentation); the DLow stage builds on this."""
        return self._encode(batch, None)

    def prior(self, ctx: AgentContext) -> tuple[Tensor, Tensor]:
        """Learned prior p(z | X): mean and log-variance [B, N, z]."""
        return self.p_z_net(ctx.agent_context).chunk(2, dim=-1)

    def posterior(self, ctx: AgentContext, fut: Tensor, fut_mask: Tensor) -> tuple[Tensor, Tensor]:
        """q(z | X, Y) from the future encoder; fut [B, N, T, 2] scene-normalised."""
        b, n, t, _ = fut.shape
        fut = _fill_from_earlier(fut, fut_mask, ctx.current)
        vel = fut - torch.cat([ctx.current[:, :, None], fut[:, :, :-1]], dim=2)
        feats = torch.cat([fut, vel, ctx.static[:, :, None].expand(-1, -1, t, -1)], dim=-1)
        tokens = feats.transpose(1, 2).reshape(b, t * n, -1)
        agents = torch.arange(t * n, device=fut.device) % n
        mem_agents = torch.arange(ctx.memory.shape[1], device=fut.device) % n
        x = self.fut_time(self.fut_in(tokens), torch.arange(t, device=fut.device).repeat_interleave(n))
        same = agents[:, None] == agents[None, :]
        mem_same = agents[:, None] == mem_agents[None, :]
        allowed = ctx.agent_mask.repeat(1, t)[:, None, None, :]
        mem_allowed = ctx.agent_mask.repeat(1, ctx.memory.shape[1] // n)[:, None, None, :]
        for layer in self.fut_layers:
            x = layer(
                x,
                layer.self_attn.keys(x),
                same,
                allowed,
                layer.cross_attn.keys(ctx.memory),
                mem_same,
                mem_allowed,
            )
        return self.q_z_net(x.reshape(b, t, n, -1).mean(1)).chunk(2, dim=-1)

    # ----------------------------------------------------------------- decoder
    def decode(self, ctx: AgentContext, z: Tensor, cache: bool = True) -> Tensor:
        """Autoregressive decoding of K latents per agent: z [B, N, K, z] -> positions [B, N, K, T, 2]
        (scene-normalised). The K samples are independent; agents interact within each sample.

        `cache=True` projects each step's new tokens only and reuses earlier keys/values; `cache=False`
        re-runs the decoder over the whole growing sequence each step, as the original does. Under the
        block-causal mask the two are equal (in training only dropout is drawn once instead of per re-run).
        """
        b, n, k, _ = z.shape
        device = z.device
        zk = z.transpose(1, 2)  # [B, K, N, z]
        static = ctx.static[:, None].expand(b, k, n, -1)
        current = ctx.current[:, None].expand(b, k, n, 2)
        mem = ctx.memory[:, None]  # [B, 1, Lm, D], broadcast over samples
        mem_keys = [layer.cross_attn.keys(mem) for layer in self.dec_layers]
        mem_agents = torch.arange(mem.shape[2], device=device) % n
        mem_allowed = ctx.agent_mask.repeat(1, mem.shape[2] // n)[:, None, None, None, :]  # [B,1,1,1,Lm]
        feedback = current
        outputs, inputs = [], []
        caches: list[tuple[Tensor, Tensor, Tensor] | None] = [None] * len(self.dec_layers)
        for step in range(self.fut_len):
            step_in = torch.cat([feedback, zk, static], dim=-1)  # [B, K, N, F]
            if cache:
                x = self.dec_time(self.dec_in(step_in), step)
                q_agents = torch.arange(n, device=device)
                k_agents = torch.arange((step + 1) * n, device=device) % n
                allowed = ctx.agent_mask.repeat(1, step + 1)[:, None, None, None, :]
            else:
                inputs.append(step_in)
                times = torch.arange(step + 1, device=device).repeat_interleave(n)
                x = self.dec_time(self.dec_in(torch.cat(inputs, dim=2)), times)
                q_agents = k_agents = torch.arange((step + 1) * n, device=device) % n
                causal = times[:, None] >= times[None, :]
                allowed = causal & ctx.agent_mask.repeat(1, step + 1)[:, None, None, None, :]
            same = q_agents[:, None] == k_agents[None, :]
            mem_same = q_agents[:, None] == mem_agents[None, :]
            for i, layer in enumerate(self.dec_layers):
                new = layer.self_attn.keys(x)
                if cache:
                    prev = caches[i]
                    new = (
                        new
                        if prev is None
                        else tuple(torch.cat(pair, dim=-2) for pair in zip(prev, new, strict=True))
                    )
                    caches[i] = new
                x = layer(x, new, same, allowed, mem_keys[i], mem_same, mem_allowed)
            pos = self.dec_out(self.dec_mlp(x[:, :, -n:])) + current  # [B, K, N, 2]
            outputs.append(pos)
            feedback = pos.detach() if (self.training and self.ar_detach) else pos
        return torch.stack(outputs, dim=3).transpose(1, 2)  # [B, N, K, T, 2]

    # ----------------------------------------------------------------- interface
    def forward(
        self, batch: SceneBatch, num_samples: int | None = None, z: Tensor | None = None
    ) -> Prediction:
        """K samples from the learned prior; `z` [B, N, K, z_dim] fixes the latents (standard-normal noise
        is drawn otherwise)."""
        ctx = self.context(batch)
        if z is None:
            mu, logvar = self.prior(ctx)
            k = num_samples or self.default_num_samples
            eps = torch.randn(*mu.shape[:2], k, self.z_dim, device=mu.device, dtype=mu.dtype)
            z = mu[:, :, None] + (0.5 * logvar[:, :, None]).exp() * eps
        samples = self.decode(ctx, z) * self.traj_scale + ctx.origin[:, None, None, None]
        k = samples.shape[2]
        probs = torch.full(samples.shape[:3], 1.0 / k, device=samples.device, dtype=samples.dtype)
        return Prediction(samples=samples, probs=probs)

    def loss(self, batch: SceneBatch) -> dict[str, Tensor]:
        """MSE of the posterior reconstruction + per-scene free-bits KL + best-of-K prior-sample loss."""
        b = batch.batch_size
        theta = None
        if self.training and self.rotate_scenes:
            theta = torch.rand(b, device=batch.device, dtype=batch.hist.dtype) * (2 * math.pi)
        ctx = self._encode(batch, theta)
        fut = self.future_targets(batch, ctx.origin, theta)
        q_mu, q_logvar = self.posterior(ctx, fut, batch.fut_mask)
        p_mu, p_logvar = self.prior(ctx)
        k = self.default_num_samples
        z_q = q_mu[:, :, None] + (0.5 * q_logvar[:, :, None]).exp() * torch.randn_like(q_mu[:, :, None])
        eps = torch.randn(*p_mu.shape[:2], k, self.z_dim, device=p_mu.device, dtype=p_mu.dtype)
        z_p = p_mu[:, :, None] + (0.5 * p_logvar[:, :, None]).exp() * eps
        pred = self.decode(ctx, torch.cat([z_q, z_p], dim=2))  # [B, N, 1 + K, T, 2]
        fmask = batch.fut_mask[:, :, None, :, None].to(pred.dtype)
        err = (((pred - fut[:, :, None]) ** 2) * fmask).sum((-1, -2))  # [B, N, 1 + K]
        agents = batch.agent_mask & batch.fut_mask.any(-1)
        mse = scene_average(per_scene_mean(err[:, :, 0], agents), agents)
        kld = clamped_scene_kl(q_mu, q_logvar, p_mu, p_logvar, agents, self.kl_clip)
        sample = scene_average(per_scene_mean(err[:, :, 1:].amin(-1), agents), agents)
        return {"loss": mse + kld + sample, "mse": mse, "kld": kld, "sample": sample}

"""The polyline generator: an autoregressive transformer over vertex tokens.

A polyline is the token sequence x1, y1, x2, y2, ..., EOS on the BEV grid
(``vmn.tokens``: x in 1..nx, y in 1..ny, 0 = EOS). Each token embeds as value +
coordinate (x or y) + vertex position; the sequence is preceded by a prefix of
one class token and k keypoint tokens (the keypoints quantized to the grid). Every layer cross-attends to BEV features:

- ``memory = "box"`` (CPU default): the features sampled on an S x S grid inside
  the element's keypoint box (plus a margin), so each polyline attends to S*S tokens;
- ``memory = "full"``: the whole level-0 BEV map, as the official code does.

Keys and values are projected once per sample on the BEV map and then sampled
(bilinear sampling with border padding commutes with a linear map), never once
per polyline. Logits are masked so EOS may only come where an x would.

Decoding picks tokens (greedy or top-p) and feeds them back as trained; the vertex
*coordinate* it reports is the probability-weighted mean of the cells within
``vertex_window`` of each picked token (0, the default: the token's cell centre, as
in the paper). The generator's coordinate distributions are a few metres wide, and
their local mean often lies closer to the true line than their mode's cell centre.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from vmn.model.config import MapModelConfig
from vmn.model.detector import KEYPOINT_COUNT
from vmn.tokens import EOS


def sine_position(height: int, width: int, channels: int) -> torch.Tensor:
    """[channels, height, width] fixed sine/cosine encoding of the cell centres (DETR style)."""
    if channels % 4:
        raise ValueError(f"d_model must be divisible by 4 for the BEV position encoding, got {channels}")
    quarter = channels // 4
    freqs = 10000.0 ** (-torch.arange(quarter, dtype=torch.float32) / quarter) * 2 * math.pi
    ys = (torch.arange(height, dtype=torch.float32) + 0.5) / height
    xs = (torch.arange(width, dtype=torch.float32) + 0.5) / width
    ey = ys[:, None] * freqs[None]                                            # [H, q]
    ex = xs[:, None] * freqs[None]                                            # [W, q]
    y_part = torch.cat([ey.sin(), ey.cos()], dim=1)[:, None, :].expand(height, width, 2 * quarter)
    x_part = torch.cat([ex.sin(), ex.cos()], dim=1)[None, :, :].expand(height, width, 2 * quarter)
    return torch.cat([x_part, y_part], dim=-1).permute(2, 0, 1).contiguous()


def sine_encoding(points: torch.Tensor, channels: int) -> torch.Tensor:
    """[..., 2] coordinates in [0, 1] -> [..., 2 * channels] sine/cosine features (channels per axis)."""
    half = channels // 2
    freqs = 10000.0 ** (-torch.arange(half, dtype=points.dtype, device=points.device) / half) * 2 * math.pi
    angles = points[..., None] * freqs                                        # [..., 2, half]
    return torch.cat([angles.sin(), angles.cos()], dim=-1).flatten(-2)


def keypoint_tokens(keypoints: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """[n, k, 2] keypoints in [0, 1] -> [n, k, 2] int64 tokens (x in 1..nx, y in 1..ny)."""
    nx, ny = grid
    size = keypoints.new_tensor([nx, ny])
    cells = (keypoints * size).floor().long()
    return torch.minimum(cells.clamp(min=0), (size - 1).long()) + 1


def augment_vertices(tokens: torch.Tensor, lengths: torch.Tensor, prob: float, std: float,
                     grid: tuple[int, int]) -> torch.Tensor:
    """Paper augmentation: with probability ``prob`` a vertex gets i.i.d. Gaussian noise (``std`` cells)
    on x and y. tokens [n, T], lengths [n] (incl. EOS) -> noisy copy; EOS and padding untouched."""
    n, T = tokens.shape
    positions = torch.arange(T, device=tokens.device)
    is_vertex = positions[None] < (lengths[:, None] - 1)
    chosen = torch.rand(n, T // 2, device=tokens.device) < prob
    chosen = chosen.repeat_interleave(2, dim=1)
    chosen = torch.cat([chosen, chosen.new_zeros(n, T - chosen.shape[1])], dim=1) & is_vertex
    noisy = tokens + (torch.randn(n, T, device=tokens.device) * std).round().long() * chosen
    upper = torch.where(positions % 2 == 0, grid[0], grid[1])[None]
    return torch.where(is_vertex, noisy.clamp(min=1).minimum(upper), tokens)


def jitter_keypoints(keypoints: torch.Tensor, noise: tuple[float, float],
                     window_size: tuple[float, float]) -> torch.Tensor:
    """Keypoints as a detector would find them: i.i.d. Gaussian noise with std ``noise[0]``
    metres along the axis of each element's larger keypoint extent and ``noise[1]`` along the
    other (a line's ends are less certain than its lateral position).
    keypoints [n, k, 2] in [0, 1] window coordinates -> the same shape, clamped to the window."""
    size = keypoints.new_tensor(window_size)                                  # [2] metres
    extent = (keypoints.amax(1) - keypoints.amin(1)) * size                   # [n, 2] metres
    along_x = (extent[:, 0] >= extent[:, 1])[:, None]                         # [n, 1]
    along, across = noise
    std = torch.where(along_x, keypoints.new_tensor([along, across]),
                      keypoints.new_tensor([across, along]))                 # [n, 2] metres
    return (keypoints + torch.randn_like(keypoints) * std[:, None] / size).clamp(0.0, 1.0)


class SelfAttention(nn.Module):
    """Causal self-attention with an optional key/value cache.

    forward: x [n, s, d], cache (dict or None) -> [n, s, d]. A cache starts as
    ``{"capacity": max sequence length}``; the first call (the prefix) allocates its
    buffers, every later call appends one token in place (s = 1).
    """

    def __init__(self, d_model: int, heads: int, dropout: float):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)

    def forward(self, x: torch.Tensor, cache: dict | None = None) -> torch.Tensor:
        n, s, d = x.shape
        q, k, v = self.qkv(x).view(n, s, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        causal = s > 1
        if cache is not None:
            if "k" not in cache:
                shape = (n, self.heads, cache["capacity"], d // self.heads)
                cache.update(k=k.new_zeros(shape), v=v.new_zeros(shape), length=0)
            start = cache["length"]
            if start and s != 1:
                raise ValueError("a filled key/value cache takes one token per step")
            cache["k"][:, :, start: start + s] = k
            cache["v"][:, :, start: start + s] = v
            cache["length"] = start + s
            k, v = cache["k"][:, :, : start + s], cache["v"][:, :, : start + s]
        y = F.scaled_dot_product_attention(q, k, v, is_causal=causal,
                                           dropout_p=self.dropout if self.training else 0.0)
        return self.proj(y.transpose(1, 2).reshape(n, s, d))


class CrossAttention(nn.Module):
    """forward: x [n, s, d], keys/values [n, M, d] (already projected) -> [n, s, d]."""

    def __init__(self, d_model: int, heads: int, dropout: float):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.q = nn.Linear(d_model, d_model)
        self.kv = nn.Linear(d_model, 2 * d_model)   # applied to the BEV map, once per sample
        self.proj = nn.Linear(d_model, d_model)

    def forward(self, x: torch.Tensor, keys: torch.Tensor, values: torch.Tensor) -> torch.Tensor:
        n, s, d = x.shape
        h = self.heads
        q = self.q(x).view(n, s, h, d // h).transpose(1, 2)
        k = keys.view(n, keys.shape[1], h, d // h).transpose(1, 2)
        v = values.view(n, values.shape[1], h, d // h).transpose(1, 2)
        y = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return self.proj(y.transpose(1, 2).reshape(n, s, d))


class GeneratorLayer(nn.Module):
    """Pre-norm decoder layer. forward: x [n, s, d], (keys, values) [n, M, d], cache -> [n, s, d]."""

    def __init__(self, d_model: int, heads: int, ffn_dim: int, dropout: float):
        super().__init__()
        self.self_attn = SelfAttention(d_model, heads, dropout)
        self.cross_attn = CrossAttention(d_model, heads, dropout)
        self.ffn = nn.Sequential(nn.Linear(d_model, ffn_dim), nn.GELU(), nn.Linear(ffn_dim, d_model))
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d_model), nn.LayerNorm(d_model), nn.LayerNorm(d_model)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x, memory, cache=None):
        x = x + self.dropout(self.self_attn(self.norm1(x), cache))
        x = x + self.dropout(self.cross_attn(self.norm2(x), *memory))
        return x + self.dropout(self.ffn(self.norm3(x)))


class PolylineGenerator(nn.Module):
    """p(vertex tokens | class, keypoints, BEV).

    Inputs shared by ``forward`` and ``generate`` (n polylines over a batch of B frames):
    bev [B, d, H, W] (level 0), batch_index [n], labels [n], keypoints [n, k, 2] in [0, 1].
    """

    def __init__(self, config: MapModelConfig):
        super().__init__()
        gen, d = config.generator, config.d_model
        self.config, self.d_model = gen, d
        self.grid = tuple(config.grid)
        self.window_size = (config.window[1] - config.window[0], config.window[3] - config.window[2])
        self.k = KEYPOINT_COUNT[config.detector.keypoint]
        self.max_tokens = 2 * gen.max_vertices + 1
        vocab = max(self.grid) + 1
        self.value_embed = nn.Embedding(vocab, d)
        self.coord_embed = nn.Embedding(2, d)
        self.vertex_embed = nn.Embedding(gen.max_vertices + 1, d)
        self.class_embed = nn.Embedding(len(config.classes), d)
        # Keypoints embed through a sine encoding of their cell centres, not a lookup table: the
        # detector's keypoints are a cell or two off the ground truth the generator was trained
        # on, and a smooth embedding maps nearby cells to nearby inputs.
        self.kp_embed = nn.Sequential(nn.Linear(2 * d, d), nn.ReLU(), nn.Linear(d, d))
        self.kp_index_embed = nn.Embedding(self.k, d)
        self.layers = nn.ModuleList(GeneratorLayer(d, gen.heads, gen.ffn_dim, gen.dropout) for _ in range(gen.layers))
        self.norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, vocab)
        nx, ny = config.grid
        bev_h, bev_w = ny // config.bev_downsample, nx // config.bev_downsample
        self.register_buffer("bev_position", sine_position(bev_h, bev_w, d), persistent=False)
        self.register_buffer("allowed", self._allowed_tokens(vocab), persistent=False)

    def _allowed_tokens(self, vocab: int) -> torch.Tensor:
        """[T, vocab] bool: x steps take 0..nx (EOS only after two vertices), y steps take 1..ny."""
        nx, ny = self.grid
        allowed = torch.zeros(self.max_tokens, vocab, dtype=torch.bool)
        allowed[0::2, 1: nx + 1] = True
        allowed[4::2, EOS] = True
        allowed[1::2, 1: ny + 1] = True
        allowed[-1] = False
        allowed[-1, EOS] = True   # the last step can only end the line
        return allowed

    # ---- conditioning -------------------------------------------------------------------
    def memory(self, bev: torch.Tensor, batch_index: torch.Tensor, keypoints: torch.Tensor):
        """Per layer (keys, values), each [n, M, d]: M = box_samples**2 ("box") or H*W ("full")."""
        B, d, H, W = bev.shape
        flat = (bev + self.bev_position).flatten(2).transpose(1, 2)             # [B, HW, d]
        if self.config.memory == "box":
            grid, slot = self._box_grid(keypoints, batch_index, B)
        out = []
        for layer in self.layers:
            kv = layer.cross_attn.kv(flat)                                       # [B, HW, 2d]
            if self.config.memory == "full":
                kv = kv[batch_index]                                             # [n, HW, 2d]
            else:
                kv_map = kv.transpose(1, 2).reshape(B, 2 * d, H, W)
                sampled = F.grid_sample(kv_map, grid, mode="bilinear", padding_mode="border", align_corners=False)
                kv = sampled.permute(0, 2, 3, 1)[batch_index, slot]               # [n, S*S, 2d]
            out.append((kv[..., :d].contiguous(), kv[..., d:].contiguous()))
        return out

    def _box_grid(self, keypoints, batch_index, batch_size):
        """grid [B, max lines per frame, S*S, 2] in [-1, 1] and each line's slot [n] in its frame."""
        S = self.config.box_samples
        margin = keypoints.new_tensor([self.config.box_margin / s for s in self.window_size])
        low = keypoints.min(dim=1).values - margin
        high = keypoints.max(dim=1).values + margin
        steps = (torch.arange(S, dtype=keypoints.dtype, device=keypoints.device) + 0.5) / S
        gy, gx = torch.meshgrid(steps, steps, indexing="ij")
        unit = torch.stack([gx, gy], dim=-1).reshape(1, S * S, 2)
        points = low[:, None] + (high - low)[:, None] * unit                    # [n, S*S, 2] in [0, 1]
        one_hot = F.one_hot(batch_index, batch_size)
        slot = (one_hot.cumsum(0) - 1).gather(1, batch_index[:, None])[:, 0]
        width = int(one_hot.sum(0).max()) if len(batch_index) else 1
        grid = keypoints.new_zeros(batch_size, width, S * S, 2)
        grid[batch_index, slot] = 2.0 * points - 1.0
        return grid, slot

    def embed_prefix(self, labels: torch.Tensor, keypoints: torch.Tensor) -> torch.Tensor:
        """[n, 1 + k, d]: the class token, then one token per keypoint."""
        centres = (keypoint_tokens(keypoints, self.grid).float() - 0.5) / keypoints.new_tensor(self.grid)
        kp = self.kp_embed(sine_encoding(centres, self.d_model)) + self.kp_index_embed.weight[None]
        return torch.cat([self.class_embed(labels)[:, None], kp], dim=1)

    def embed_tokens(self, tokens: torch.Tensor, start: int) -> torch.Tensor:
        """tokens [n, t] at sequence positions start .. start + t - 1 -> [n, t, d]."""
        positions = torch.arange(start, start + tokens.shape[1], device=tokens.device)
        return self.value_embed(tokens) + self.coord_embed(positions % 2) + self.vertex_embed(positions // 2)

    def _decode(self, x, memory, caches=None) -> torch.Tensor:
        for i, layer in enumerate(self.layers):
            x = layer(x, memory[i], None if caches is None else caches[i])
        return self.norm(x)

    # ---- training -----------------------------------------------------------------------
    def forward(self, bev, batch_index, labels, keypoints, tokens) -> torch.Tensor:
        """Teacher forcing. tokens [n, T] (inputs; targets are the same tokens) -> logits [n, T, vocab]."""
        T = tokens.shape[1]
        memory = self.memory(bev, batch_index, keypoints)
        prefix = self.embed_prefix(labels, keypoints)
        x = torch.cat([prefix, self.embed_tokens(tokens[:, :-1], 0)], dim=1)
        logits = self.head(self._decode(x, memory)[:, prefix.shape[1] - 1:])
        return logits.masked_fill(~self.allowed[:T], float("-inf"))

    # ---- inference ----------------------------------------------------------------------
    @torch.no_grad()
    def generate(self, bev, batch_index, labels, keypoints, greedy: bool = True, top_p: float = 0.9,
                 rng: torch.Generator | None = None, use_cache: bool = True):
        """Decode all polylines in parallel; finished lines leave the batch.

        Returns tokens [n, T] (EOS after the end), token_probs [n, T] (probability of each chosen
        token) and coordinates [n, T] float64 (each chosen token refined by ``local_mean``; 0 at EOS).
        """
        n, T = len(labels), self.max_tokens
        tokens = torch.full((n, T), EOS, dtype=torch.int64, device=bev.device)
        probs = torch.ones(n, T, device=bev.device)
        coordinates = torch.zeros(n, T, dtype=torch.float64, device=bev.device)
        if n == 0:
            return tokens, probs, coordinates
        memory = self.memory(bev, batch_index, keypoints)
        prefix = self.embed_prefix(labels, keypoints)
        caches = [{"capacity": prefix.shape[1] + T} for _ in self.layers] if use_cache else None
        active = torch.arange(n, device=bev.device)
        x = prefix
        for t in range(T):
            logits = self.head(self._decode(x, memory, caches)[:, -1])
            logits = logits.masked_fill(~self.allowed[t], float("-inf"))
            p = logits.softmax(dim=-1)
            choice = p.argmax(dim=-1) if greedy else _top_p_sample(p, top_p, rng)
            tokens[active, t] = choice
            probs[active, t] = p.gather(1, choice[:, None])[:, 0]
            coordinates[active, t] = local_mean(p, choice, self.config.vertex_window)
            keep = ~((choice == EOS) & (t % 2 == 0))
            if not keep.all():
                active, choice, prefix = active[keep], choice[keep], prefix[keep]
                memory = [(k[keep], v[keep]) for k, v in memory]
                if caches is not None:
                    caches = [{name: value[keep] if torch.is_tensor(value) else value for name, value in c.items()}
                              for c in caches]
                if len(active) == 0:
                    break
            if use_cache:
                x = self.embed_tokens(choice[:, None], t)
            else:
                x = torch.cat([prefix, self.embed_tokens(tokens[active, : t + 1], 0)], dim=1)
        return tokens, probs, coordinates


def local_mean(p: torch.Tensor, choice: torch.Tensor, window: int) -> torch.Tensor:
    """p [n, vocab], chosen tokens [n] -> [n] float64: the p-weighted mean token within ``window``
    of each choice (the choice itself for window 0; 0 where the choice is EOS)."""
    if window == 0:
        return choice.double()
    ids = torch.arange(p.shape[1], device=p.device)
    near = ((ids[None] - choice[:, None]).abs() <= window) & (ids[None] != EOS)
    mass = p.double() * near
    mean = (mass * ids).sum(dim=-1) / mass.sum(dim=-1).clamp(min=torch.finfo(torch.float64).tiny)
    return torch.where(choice == EOS, 0.0, mean)


def _top_p_sample(p: torch.Tensor, top_p: float, rng: torch.Generator | None) -> torch.Tensor:
    """Nucleus sampling: p [n, vocab] -> [n] token ids from the smallest set with mass >= top_p."""
    sorted_p, order = p.sort(dim=-1, descending=True)
    outside = sorted_p.cumsum(dim=-1) - sorted_p > top_p
    sorted_p = sorted_p.masked_fill(outside, 0.0)
    picked = torch.multinomial(sorted_p / sorted_p.sum(dim=-1, keepdim=True), 1, generator=rng)
    return order.gather(1, picked)[:, 0]


def polyline_from_tokens(tokens: torch.Tensor, probs: torch.Tensor, coordinates: torch.Tensor | None = None):
    """One decoded row -> (vertices [N, 2] on the token scale, per-vertex scores [N] = p(x) * p(y)).

    The vertices are the tokens themselves (int64), or their refined ``coordinates`` (float64) if given.
    """
    x_steps = torch.arange(0, len(tokens), 2, device=tokens.device)
    ends = x_steps[tokens[x_steps] == EOS]
    end = int(ends[0]) if len(ends) else len(tokens) - len(tokens) % 2
    pairs = (tokens if coordinates is None else coordinates)[:end].view(-1, 2)
    scores = probs[:end].view(-1, 2).prod(dim=1)
    return pairs, scores

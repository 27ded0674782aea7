"""The mmTransformer-style forecaster (Liu et al., CVPR 2021), compact.

Stacked transformers refine a fixed set of learned proposal queries:

1. motion extractor: a transformer encoder over the agent's history steps; the
   proposals (R regions x S per region) cross-attend to it;
2. map aggregator (only when the model has a map): every map element becomes one
   token through a VectorNet polyline subgraph; the proposals cross-attend to
   the tokens. Built without a map, the model has no such module and never reads
   ``batch["map"]``;
3. BEV attention (only when the model reads the mapper's BEV features, map sources
   ``pred+bev`` and ``bev``): each of the agent's BEV tokens (``bev_tokens.py``: the
   features at fixed agent-frame points, plus an embedding of the point) is a key the
   proposals cross-attend to, beside an always-present empty token, their update gated by a
   learnt scalar that starts shut (``bev_gate``), or passed through a learnt d x d map that starts
   at zero (``bev_projection``). This is the direct BEV attention of Gu et al. (ECCV 2024), at a
   few points per agent;
4. social constructor: an encoder across the agent and its neighbours (each
   history a polyline-subgraph token, as in VectorNet), then the proposals
   cross-attend to the result;
5. heads: regression (per-step offsets, summed cumulatively into a trajectory)
   and confidence (one logit per proposal, softmax across proposals).

Coordinates enter and leave in metres, agent frame; inside they are divided by
``coord_scale``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from forecasting.encoding import MAP_FEATURES
from forecasting.rts import select_modes
from forecasting.subgraph import PolylineSubgraph
from vmn.lanes import LaneConfig
from vmn.protocol import class_set
from vmn.types import LABELS

HISTORY_FEATURES = 5  # x, y, cos, sin, valid
# Matrix products of fewer rows than this are left as torch's modules lay them out. Below it MKL
# takes other GEMM kernels (at 5-11 rows on this project's machines, at two threads and not at
# one), whose float sums differ in the last bit with the rows' order and count; at or above it a
# row's result depends on that row alone, which is what the inference fast paths (Forecaster.modes,
# train.predict_batch) rely on to give the very numbers of forward.
MIN_GEMM_ROWS = 12


# Fields only the map aggregator reads: a no-map forecaster is the same model whatever they are.
MAP_BRANCH_FIELDS = ("map_layers", "max_polylines", "polyline_points", "map_classes", "lane_centres", "window_sides",
                     "element_length")
# Fields only the BEV attention reads: a forecaster without it is the same model whatever they are.
BEV_BRANCH_FIELDS = ("bev_ahead", "bev_across", "bev_layers", "bev_channels", "bev_gate", "bev_projection")
LANE_CENTRES = ("none", "derived", "derived_forward", "derived_connected")


@dataclass
class ForecastModelConfig:
    """The ``[forecast_model]`` table. Defaults are the CPU preset."""

    d_model: int = 64
    num_heads: int = 2
    motion_layers: int = 2
    map_layers: int = 2
    social_layers: int = 1
    subgraph_layers: int = 3
    feedforward: int = 128
    dropout: float = 0.0
    num_regions: int = 6             # RTS regions (k-means over training endpoints)
    proposals_per_region: int = 6    # 6 x 6 = 36 proposals, as in mmTransformer with RTS
    num_modes: int = 6               # K trajectories returned
    max_polylines: int = 32          # nearest map elements the aggregator sees (16 drop far-ahead ones)
    polyline_points: int = 10        # vertices each element is resampled to
    coord_scale: float = 10.0        # metres per model unit
    # Add the predicted offsets to a constant-velocity rollout of the history instead of to the
    # origin (not in mmTransformer; helps when there are few training samples).
    velocity_anchor: bool = False
    # The map classes the model reads: a protocol name of vmn/protocol.py ("paper", "lanes") or
    # class names. Every map is cut to them before the model sees it (forecasting/map_sources.py);
    # a benchmark run sets them from its protocol. The default keeps whatever classes a map has,
    # as models did before the class protocol.
    map_classes: str | tuple[str, ...] = LABELS
    # "derived": lane centres found between the map's own dividers and boundaries (vmn/lanes.py)
    # join its elements when it has no centerline of its own, since such a map still bounds its
    # lanes; "none": the map's elements alone. The default is the behaviour of models before the
    # option; the CPU preset derives them. "derived_forward": derived, and each drawn in the
    # direction of the agent's heading (reversed where its end lies behind its start in the agent
    # frame), since a centre derived from undirected lines has no travel direction of its own.
    # "derived_connected": derived, and joined through the junctions where no line bounds a lane
    # (vmn/lane_connectors.py), which "derived" leaves without centres. It finds more of the true
    # lanes, and the forecaster gains no more from them (BENCHMARKS.md).
    lane_centres: str = "none"
    # The four sides of the map's perception window as elements of no class (forecasting/encoding.py):
    # an agent about to leave the window sees its lines stop there, and without the sides it cannot
    # tell a line that ends from a window that does (the GT-map model does worse than the no-map one
    # on such agents; BENCHMARKS.md). Every map source has a window, so this adds no information
    # about the road.
    window_sides: bool = False
    # Metres: a map element longer than this is cut into equal pieces of at most this length before
    # the nearest max_polylines are chosen (forecasting/map_sources.py cut_elements), as
    # VectorNet-style encoders cut lanes into segments, so that each token stands for the stretch
    # of line near it and polyline_points vertices follow a long curve closely (a 60 m boundary
    # resampled whole to 10 vertices has them 6.7 m apart). 0 keeps every element whole.
    element_length: float = 0.0
    # The mapper's BEV features (map sources pred+bev and bev): the agent-frame points each sample
    # reads them at, metres along the agent's heading x across it (6 m behind to 34 m ahead: the
    # ground its 3 s future covers; the lane beside it on each side), the decoder layers that
    # attend to them, and their channels (the map model's d_model).
    bev_ahead: tuple[float, ...] = (-6.0, 2.0, 10.0, 18.0, 26.0, 34.0)
    bev_across: tuple[float, ...] = (-4.0, 0.0, 4.0)
    bev_layers: int = 1
    bev_channels: int = 128
    # Gate the BEV attention's update (Flamingo's gated cross-attention): proposals move to the
    # attention's output by tanh(g), g a learnt scalar starting at 0, so a forecaster warm-started
    # from its twin without BEV attention starts as that twin, not from a freshly disturbed one.
    bev_gate: bool = True
    # Instead of the scalar gate (bev_gate = false), pass the update (the attention's output minus
    # the proposals) through a d x d linear map that starts at zero (ControlNet's zero convolution):
    # the warm start is kept as with the gate, and the map can let some directions of the update
    # through and not others, where the scalar must take all of it or none. It does open, and the
    # features it lets through fit the training frames more than new ones (BENCHMARKS.md).
    bev_projection: bool = False

    @property
    def bev_points(self) -> np.ndarray:
        """The agent-frame points the BEV features are read at -> [T, 2] metres, ahead-major."""
        x, y = np.meshgrid(np.asarray(self.bev_ahead, dtype=np.float64),
                           np.asarray(self.bev_across, dtype=np.float64), indexing="ij")
        return np.stack([x.ravel(), y.ravel()], axis=-1)

    @property
    def derives_lane_centres(self) -> bool:
        return self.lane_centres != "none"

    @property
    def lane_config(self) -> LaneConfig:
        """How this forecaster derives lane centres (when it does)."""
        return LaneConfig(connect_ends=self.lane_centres == "derived_connected")

    @property
    def forward_classes(self) -> tuple[str, ...]:
        """The classes whose elements the encoding turns along the agent's heading."""
        return ("centerline",) if self.lane_centres == "derived_forward" else ()

    def __post_init__(self):
        self.map_classes = class_set(self.map_classes, "forecast_model.map_classes")
        if self.lane_centres not in LANE_CENTRES:
            raise ValueError(f"forecast_model.lane_centres: expected one of {', '.join(LANE_CENTRES)}, "
                             f"got {self.lane_centres!r}")
        if self.lane_centres == "derived_forward" and "centerline" in self.map_classes:
            raise ValueError("forecast_model.lane_centres: derived_forward turns lane centres along each agent's "
                             "heading, which would reverse a map's own directed centerlines; use it with a class "
                             "set without centerline")
        self.bev_ahead, self.bev_across = tuple(self.bev_ahead), tuple(self.bev_across)
        if (not self.bev_ahead or not self.bev_across or self.bev_layers < 1 or self.bev_channels < 1
                or not np.isfinite(self.bev_points).all()):
            raise ValueError("forecast_model: bev_ahead and bev_across need finite points, bev_layers and "
                             "bev_channels at least 1")
        if not (np.isfinite(self.element_length) and self.element_length >= 0):
            raise ValueError(f"forecast_model.element_length: expected 0 (whole elements) or a positive number of "
                             f"metres, got {self.element_length}")
        if self.bev_gate and self.bev_projection:
            raise ValueError("forecast_model: bev_projection replaces the scalar gate; set bev_gate = false with it")
        if self.d_model % self.num_heads or self.d_model % 2:
            raise ValueError("forecast_model: d_model must be even and divisible by num_heads")
        if self.num_modes > self.num_regions * self.proposals_per_region:
            raise ValueError("forecast_model: num_modes exceeds num_regions * proposals_per_region")


def _encoder(config: ForecastModelConfig, layers: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(config.d_model, config.num_heads, config.feedforward, config.dropout,
                                       batch_first=True)
    return nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)


def _decoder(config: ForecastModelConfig, layers: int) -> nn.TransformerDecoder:
    layer = nn.TransformerDecoderLayer(config.d_model, config.num_heads, config.feedforward, config.dropout,
                                       batch_first=True)
    return nn.TransformerDecoder(layer, layers)


class HistoryEncoder(nn.Module):
    """Per-step embedding + transformer encoder over one agent's history steps."""

    def __init__(self, config: ForecastModelConfig, history_steps: int):
        super().__init__()
        self.embed = nn.Linear(HISTORY_FEATURES, config.d_model)
        self.position = nn.Parameter(torch.randn(history_steps, config.d_model) * 0.02)
        self.encoder = _encoder(config, config.motion_layers)

    def forward(self, history: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """history [B, H, 4] (scaled), valid [B, H] -> tokens [B, H, d]. The current step is always valid."""
        x = self.embed(torch.cat([history, valid[..., None].float()], dim=-1)) + self.position
        return self.encoder(x, src_key_padding_mask=~valid)


class Forecaster(nn.Module):
    def __init__(self, config: ForecastModelConfig, history_steps: int, future_steps: int, use_map: bool,
                 use_bev: bool = False):
        super().__init__()
        self.config, self.history_steps, self.future_steps, self.use_map = config, history_steps, future_steps, use_map
        self.use_bev = use_bev
        d, p = config.d_model, config.num_regions * config.proposals_per_region
        self.history_encoder = HistoryEncoder(config, history_steps)
        self.proposals = nn.Embedding(p, d)
        self.motion_decoder = _decoder(config, config.motion_layers)
        if use_map:
            self.subgraph = PolylineSubgraph(MAP_FEATURES, d, config.subgraph_layers)
            # Attended alongside the map tokens so that an agent whose map is empty still has a key.
            self.empty_map_token = nn.Parameter(torch.zeros(1, 1, d))
            self.map_decoder = _decoder(config, config.map_layers)
        if use_bev:
            # Every parameter of the branch is named bev_*: a model with it can start from one without.
            self.bev_norm = nn.LayerNorm(config.bev_channels)
            self.bev_features = nn.Linear(config.bev_channels, d)
            self.bev_position = nn.Sequential(nn.Linear(2, d), nn.ReLU(), nn.Linear(d, d))
            self.bev_empty_token = nn.Parameter(torch.zeros(1, 1, d))
            self.bev_decoder = _decoder(config, config.bev_layers)
            if config.bev_gate:
                self.bev_gate = nn.Parameter(torch.zeros(()))
            if config.bev_projection:
                self.bev_projection = nn.Linear(d, d)
                nn.init.zeros_(self.bev_projection.weight)
                nn.init.zeros_(self.bev_projection.bias)
        self.agent_subgraph = PolylineSubgraph(HISTORY_FEATURES, d, config.subgraph_layers)
        self.social_encoder = _encoder(config, config.social_layers)
        self.social_decoder = _decoder(config, config.social_layers)
        self.regression = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, future_steps * 2))
        self.confidence = nn.Sequential(nn.Linear(d, d), nn.ReLU(), nn.Linear(d, 1))
        # RTS region centres (metres, agent frame); set from the training data before training.
        self.register_buffer("region_centers", torch.zeros(config.num_regions, 2))

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """batch (see encoding.py) -> (trajectories [B, R*S, F, 2] metres, logits [B, R*S])."""
        proposals = self._proposal_features(batch)
        trajectories = self._trajectories(proposals, batch)
        logits = self.confidence(proposals).squeeze(-1)
        return trajectories, logits

    def modes(self, batch: dict[str, torch.Tensor], k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """``rts.select_modes(*self(batch), k)`` at inference cost, to the same bits ->
        ([B, k, F, 2] metres, probabilities [B, k]). Inference only (no dropout, no autograd);
        on the CPU (elsewhere it is forward then select_modes).

        The decoders run through ``_lean_decoder``, the first one's query side once for the
        batch, and the regression head only on the k chosen proposals (a proposal's trajectory
        depends on its own features alone); products that would have fewer than
        ``MIN_GEMM_ROWS`` rows are computed as ``forward`` does.
        """
        if batch["history"].device.type != "cpu":   # the fast paths are checked against MKL's kernels only
            return select_modes(*self(batch), k)
        proposals = self._proposal_features(batch, lean=True)
        logits = self.confidence(proposals).squeeze(-1)
        if proposals.shape[0] * k < MIN_GEMM_ROWS:
            return select_modes(self._trajectories(proposals, batch), logits, k)
        top = logits.topk(k, dim=1).indices                                                   # [B, k]
        chosen = torch.gather(proposals, 1, top[..., None].expand(-1, -1, proposals.shape[-1]))
        return self._trajectories(chosen, batch), torch.softmax(torch.gather(logits, 1, top), dim=1)

    def _proposal_features(self, batch: dict[str, torch.Tensor], lean: bool = False) -> torch.Tensor:
        """The proposals after the last decoder -> [B, R*S, d]; the heads read them. ``lean``
        (inference only): the decoders through ``_lean_decoder``, to the same bits."""
        history, valid = self._scaled(batch["history"]), batch["history_valid"]
        b = history.shape[0]

        memory = self.history_encoder(history, valid)
        if lean and min(b * memory.shape[1], self.proposals.num_embeddings) >= MIN_GEMM_ROWS:
            proposals = self._lean_first_motion_layer(memory, ~valid)
            proposals = _lean_decoder(self.motion_decoder.layers[1:], proposals, memory, ~valid)
        else:
            proposals = self._first_motion_layer(b, memory, ~valid)
            for layer in self.motion_decoder.layers[1:]:
                proposals = layer(proposals, memory, memory_key_padding_mask=~valid)

        if self.use_map:
            polylines, polylines_valid = _drop_padding(batch["map"], batch["map_valid"])
            map_tokens = _tokens_of_valid(self.subgraph, self._scaled(polylines), polylines_valid)
            empty = self.empty_map_token.expand(b, -1, -1)
            keys = torch.cat([empty, map_tokens], dim=1)
            key_valid = torch.cat([torch.ones(b, 1, dtype=torch.bool, device=polylines_valid.device),
                                   polylines_valid], dim=1)
            if lean:
                proposals = _lean_decoder(self.map_decoder.layers, proposals, keys, ~key_valid)
            else:
                proposals = self.map_decoder(proposals, keys, memory_key_padding_mask=~key_valid)

        if self.use_bev:
            features = self.bev_features(self.bev_norm(batch["bev"].float()))                # [B, T, d]
            tokens = features + self.bev_position(self._scaled(batch["bev_points"]))         # [B, T, d]
            keys = torch.cat([self.bev_empty_token.expand(b, -1, -1), tokens], dim=1)        # [B, 1+T, d]
            key_valid = torch.cat([torch.ones(b, 1, dtype=torch.bool, device=tokens.device),
                                   batch["bev_valid"]], dim=1)                               # [B, 1+T]
            if lean:
                attended = _lean_decoder(self.bev_decoder.layers, proposals, keys, ~key_valid)
            else:
                attended = self.bev_decoder(proposals, keys, memory_key_padding_mask=~key_valid)
            if self.config.bev_gate:
                attended = proposals + torch.tanh(self.bev_gate) * (attended - proposals)
            elif self.config.bev_projection:
                attended = proposals + self.bev_projection(attended - proposals)
            proposals = attended

        # The agent itself is token 0 of the social graph, its neighbours follow.
        neighbors, neighbors_valid = _drop_padding(batch["neighbors"], batch["neighbors_valid"])
        agents_history = torch.cat([history[:, None], self._scaled(neighbors)], dim=1)       # [B, 1+N, H, 4]
        steps_valid = torch.cat([valid[:, None], neighbors_valid], dim=1)                    # [B, 1+N, H]
        features = torch.cat([agents_history, steps_valid[..., None].float()], dim=-1)
        agents_valid = steps_valid.any(dim=-1)
        agents = _tokens_of_valid(self.agent_subgraph, features, agents_valid, steps_valid)   # [B, 1+N, d]
        social = self.social_encoder(agents, src_key_padding_mask=~agents_valid)
        if lean:
            return _lean_decoder(self.social_decoder.layers, proposals, social, ~agents_valid)
        return self.social_decoder(proposals, social, memory_key_padding_mask=~agents_valid)

    def _trajectories(self, proposals: torch.Tensor, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The regression head: proposals [B, M, d] -> trajectories [B, M, F, 2] metres."""
        offsets = self.regression(proposals).view(proposals.shape[0], -1, self.future_steps, 2)
        trajectories = offsets.cumsum(dim=2) * self.config.coord_scale
        if self.config.velocity_anchor:
            trajectories = trajectories + constant_velocity_rollout(batch["history"], batch["history_valid"],
                                                                    self.future_steps)[:, None]
        return trajectories

    def _first_motion_layer(self, b: int, memory: torch.Tensor, memory_padding: torch.Tensor) -> torch.Tensor:
        """The motion decoder's first layer on the learned proposals -> [B, R*S, d].

        Its self-attention sees the same proposals for every agent, so it runs once and is
        broadcast over the batch; the rest is torch's post-norm ``TransformerDecoderLayer``.
        """
        layer = self.motion_decoder.layers[0]
        queries = self.proposals.weight[None]
        attended = layer.self_attn(queries, queries, queries, need_weights=False)[0]
        x = layer.norm1(queries + layer.dropout1(attended)).expand(b, -1, -1)
        attended = layer.multihead_attn(x, memory, memory, key_padding_mask=memory_padding, need_weights=False)[0]
        x = layer.norm2(x + layer.dropout2(attended))
        return layer.norm3(x + layer.dropout3(layer.linear2(layer.dropout(layer.activation(layer.linear1(x))))))

    def _lean_first_motion_layer(self, memory: torch.Tensor, memory_padding: torch.Tensor) -> torch.Tensor:
        """``_first_motion_layer`` at inference: the cross-attention's query projection is the same
        for every agent too, so it also runs once."""
        layer = self.motion_decoder.layers[0]
        attention = layer.multihead_attn
        queries = self.proposals.weight[None]
        attended = layer.self_attn(queries, queries, queries, need_weights=False)[0]
        x = layer.norm1(queries + attended)                                                    # [1, P, d]
        query = F.linear(x, *_query_projection(attention))
        x = x.expand(memory.shape[0], -1, -1)
        mask = _additive_mask(memory_padding, attention.num_heads)
        x = layer.norm2(x + _lean_cross_attention(attention, x, memory, mask, query))
        return layer.norm3(x + layer.linear2(layer.activation(layer.linear1(x))))

    def _scaled(self, features: torch.Tensor) -> torch.Tensor:
        """Features [..., C] whose first two are x, y in metres -> x, y in model units."""
        return torch.cat([features[..., :2] / self.config.coord_scale, features[..., 2:]], dim=-1)


def _query_projection(attention: nn.MultiheadAttention) -> tuple[torch.Tensor, torch.Tensor]:
    e = attention.embed_dim
    return attention.in_proj_weight[:e], attention.in_proj_bias[:e]


def _additive_mask(padding: torch.Tensor, heads: int) -> torch.Tensor:
    """A key padding mask [B, S] (True: padded) as the float mask [B, heads, 1, S] (0 or -inf)
    that ``nn.MultiheadAttention`` hands to ``scaled_dot_product_attention``."""
    b, s = padding.shape
    mask = torch.zeros_like(padding, dtype=torch.float32).masked_fill_(padding, float("-inf"))
    return mask.view(b, 1, 1, s).expand(-1, heads, -1, -1).reshape(b, heads, 1, s)


def _lean_cross_attention(attention: nn.MultiheadAttention, x: torch.Tensor, memory: torch.Tensor,
                          mask: torch.Tensor, query: torch.Tensor | None = None) -> torch.Tensor:
    """``attention(x, memory, memory, key_padding_mask=..., need_weights=False)[0]`` at inference.

    The same products, bias additions and attention kernel as torch's module, kept batch-first
    (the module works sequence-first, copying its inputs and output into that layout), and
    with the float mask built once per decoder. x [B, T, d], memory [B, S, d], mask from
    ``_additive_mask``, query: x's projection (``[1, T, d]`` broadcasts over the batch) or None.
    """
    b, t, e = x.shape
    h = attention.num_heads
    if query is None:
        query = F.linear(x, *_query_projection(attention))
    q = query.view(-1, t, h, e // h).transpose(1, 2).expand(b, -1, -1, -1)              # [B, h, T, d/h]
    kv = F.linear(memory, attention.in_proj_weight[e:], attention.in_proj_bias[e:]).view(b, -1, 2, h, e // h)
    out = F.scaled_dot_product_attention(q, kv[:, :, 0].transpose(1, 2), kv[:, :, 1].transpose(1, 2), mask)
    return F.linear(out.transpose(1, 2).reshape(b, t, e), attention.out_proj.weight, attention.out_proj.bias)


def _lean_decoder_layer(layer: nn.TransformerDecoderLayer, x: torch.Tensor, memory: torch.Tensor,
                        mask: torch.Tensor) -> torch.Tensor:
    """torch's post-norm ``TransformerDecoderLayer`` at inference (no dropout), the cross-attention
    through ``_lean_cross_attention``; the self-attention is the module's own (its fused path)."""
    attended = layer.self_attn(x, x, x, attn_mask=None, key_padding_mask=None, is_causal=False,
                               need_weights=False)[0]
    x = layer.norm1(x + attended)
    x = layer.norm2(x + _lean_cross_attention(layer.multihead_attn, x, memory, mask))
    return layer.norm3(x + layer.linear2(layer.activation(layer.linear1(x))))


def _lean_decoder(layers, x: torch.Tensor, memory: torch.Tensor, padding: torch.Tensor) -> torch.Tensor:
    """``nn.TransformerDecoder`` (no final norm) at inference over ``layers``; padding [B, S] True where
    a memory slot is padded. Through the modules when x or the memory has fewer than MIN_GEMM_ROWS rows."""
    if not len(layers):
        return x
    if min(memory.shape[0] * memory.shape[1], x.shape[0] * x.shape[1]) < MIN_GEMM_ROWS:
        for layer in layers:
            x = layer(x, memory, memory_key_padding_mask=padding)
        return x
    mask = _additive_mask(padding, layers[0].multihead_attn.num_heads)
    for layer in layers:
        x = _lean_decoder_layer(layer, x, memory, mask)
    return x


def constant_velocity_rollout(history: torch.Tensor, valid: torch.Tensor, steps: int) -> torch.Tensor:
    """history [B, H, 4] metres, valid [B, H] -> [B, steps, 2]: the last observed velocity carried on.

    The velocity is the displacement between the current step and the latest valid
    step before it, per step; an agent with one observed step stands still.
    """
    h = history.shape[1]
    index = torch.arange(h, device=history.device)
    earlier = valid & (index < h - 1)
    previous = torch.where(earlier, index, torch.full_like(index, -1)).max(dim=1).values        # [B]
    previous = torch.where(previous < 0, torch.full_like(previous, h - 1), previous)
    displacement = history[:, -1, :2] - history[torch.arange(history.shape[0], device=history.device), previous, :2]
    per_step = displacement / (h - 1 - previous).clamp(min=1)[:, None].float()
    return per_step[:, None] * torch.arange(1, steps + 1, dtype=history.dtype, device=history.device)[None, :, None]


def _tokens_of_valid(subgraph: PolylineSubgraph, polylines: torch.Tensor, valid: torch.Tensor,
                     vertex_valid: torch.Tensor | None = None) -> torch.Tensor:
    """Subgraph tokens of the valid slots only; zeros in the others, which every later layer masks out.

    polylines [B, S, V, C], valid [B, S], vertex_valid [B, S, V] or None -> [B, S, d]. Encoding
    only the valid polylines saves the time of the padding (about half of the neighbour slots).
    """
    tokens = polylines.new_zeros(*valid.shape, subgraph.out.out_features)
    mask = None if vertex_valid is None else vertex_valid[valid][None]
    tokens[valid] = subgraph(polylines[valid][None], mask)[0]
    return tokens


def _drop_padding(items: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Remove the slots (dim 1) that no sample of the batch uses.

    Masked slots change nothing downstream, so this only saves time: a batch of
    maps with five elements does not pay for ``max_polylines`` of them.
    items [B, S, ...], valid [B, S] or [B, S, H] -> the same with S' <= S slots.
    """
    used = (valid.any(dim=2) if valid.dim() == 3 else valid).any(dim=0)
    return items[:, used], valid[:, used]


def build(config: ForecastModelConfig, history_steps: int, future_steps: int, use_map: bool,
          use_bev: bool = False) -> Forecaster:
    return Forecaster(config, history_steps, future_steps, use_map, use_bev)

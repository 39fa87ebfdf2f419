"""A transformer over all agents with a fixed set of modes, in the spirit of ADAPT.

Aydemir et al., "ADAPT: Efficient multi-agent trajectory prediction with adaptation", ICCV 2023:
per-agent history encoders, self-attention across agents, a fixed number of predicted modes with
scores, trained winner-takes-all. Map-free here: agents' histories are the only input.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from trajectories.predictors import features as feat
from trajectories.predictors.base import Predictor, register
from trajectories.scene import Scenes

__all__ = ["MultiModal"]


@register
class MultiModal(Predictor):
    """Transformer over agents with ``modes`` fixed output modes and mode scores.

    Every agent (target included, in the target frame of
    :mod:`trajectories.predictors.features`) is encoded by one shared GRU over its per-step
    features plus a role embedding (target / other); a transformer encoder attends over all agents'
    tokens (a key padding mask drops agents missing at time 0, so any number of agents works). The
    target's output token, with the frame context, feeds a head that predicts ``modes``
    trajectories as offsets from constant velocity (``y_t = t dt v0 + offset_t`` in the target
    frame, where ``v0`` is the last observed velocity) and a score per mode.

    Training loss (winner-takes-all): for each scene the mode with the lowest ADE to the future
    (NaN steps masked) is regressed (its ADE is the loss), plus ``score_weight`` times the
    cross-entropy of the scores against that mode's index, plus ``relax`` times the mean ADE of
    all modes (keeps unused modes near the data).

    ``sample(scenes, k)`` is deterministic (``generator`` is ignored) and returns the modes in a
    fixed order: ``order="index"`` (default) by mode index, so sample j is always head
    ``j mod modes`` (what the seed's ``index_mean`` smoothing averages across noise draws);
    ``order="score"`` by descending score. Modes are tiled to k: sample j is mode ``j mod modes``
    in that order. ``modes_and_scores(scenes)`` gives ``[B, M, T, 2]`` and probabilities ``[B, M]``.
    """

    name = "multimodal"
    horizon: int

    def __init__(
        self,
        horizon: int = 12,
        modes: int = 6,
        hidden: int = 64,
        heads: int = 4,
        layers: int = 2,
        dropout: float = 0.0,
        score_weight: float = 0.5,
        relax: float = 0.05,
        order: str = "index",
        v_min: float = 0.25,
    ) -> None:
        super().__init__()
        if order not in ("index", "score"):
            raise ValueError(f"MultiModal: expected order 'index' or 'score', got {order!r}")
        if horizon < 1 or modes < 1:
            raise ValueError(f"MultiModal: expected horizon, modes >= 1, got {horizon}, {modes}")
        if hidden % heads:
            raise ValueError(f"MultiModal: hidden={hidden} must be divisible by heads={heads}")
        self.horizon = int(horizon)
        self.modes = int(modes)
        self.hidden = int(hidden)
        self.heads = int(heads)
        self.layers = int(layers)
        self.dropout = float(dropout)
        self.score_weight = float(score_weight)
        self.relax = float(relax)
        self.order = order
        self.v_min = float(v_min)

        self.encoder = nn.GRU(feat.AGENT_FEATURES, hidden, batch_first=True)
        self.target_encoder = nn.GRU(feat.TARGET_FEATURES, hidden, batch_first=True)
        self.role = nn.Embedding(2, hidden)
        layer = nn.TransformerEncoderLayer(
            hidden, heads, dim_feedforward=2 * hidden, dropout=dropout, batch_first=True, norm_first=True
        )
        self.transformer = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        head_in = 2 * hidden + feat.CONTEXT_FEATURES
        self.trunk = nn.Sequential(nn.Linear(head_in, 2 * hidden), nn.ReLU())
        self.offsets = nn.Linear(2 * hidden, modes * self.horizon * 2)
        self.scores = nn.Linear(2 * hidden, modes)
        nn.init.normal_(self.offsets.weight, std=1e-3)
        nn.init.zeros_(self.offsets.bias)

    def config(self) -> dict[str, Any]:
        return {
            "horizon": self.horizon,
            "modes": self.modes,
            "hidden": self.hidden,
            "heads": self.heads,
            "layers": self.layers,
            "dropout": self.dropout,
            "score_weight": self.score_weight,
            "relax": self.relax,
            "order": self.order,
            "v_min": self.v_min,
        }

    def _forward(self, scenes: Scenes) -> tuple[Tensor, Tensor, feat.TargetFrame]:
        """Local modes ``[B, M, T, 2]``, score logits ``[B, M]`` and the frame."""
        dtype = self.scores.weight.dtype
        frame = feat.target_frame(scenes, v_min=self.v_min)
        x, _, valid = feat.agent_features(scenes, frame)  # all agents, [B, A, H, F]
        B, A, H, Fa = x.shape
        _, h = self.encoder(x.to(dtype).reshape(B * A, H, Fa))
        tokens = h[-1].view(B, A, self.hidden)
        is_target = torch.arange(A, device=x.device)[None] == scenes.target_index[:, None]  # [B, A]
        _, ht = self.target_encoder(feat.target_features(scenes, frame).to(dtype))
        # the target's token: its detailed history encoding (derived velocities, accelerations)
        tokens = torch.where(is_target[..., None], ht[-1][:, None].expand(-1, A, -1), tokens)
        tokens = tokens + self.role(is_target.long())
        valid = valid | is_target
        out = self.transformer(tokens, src_key_padding_mask=~valid)
        target_out = out[torch.arange(B, device=x.device), scenes.target]
        trunk = self.trunk(
            torch.cat([target_out, ht[-1], feat.context_features(scenes, frame).to(dtype)], dim=-1)
        )
        offsets = self.offsets(trunk).view(B, self.modes, self.horizon, 2)
        p = scenes.target_past
        v_last = frame.to_local((p[:, -1] - p[:, -2]) / scenes.dt).to(dtype)  # [B, 2]
        t = torch.arange(1, self.horizon + 1, device=x.device, dtype=dtype) * scenes.dt
        cv = t[None, :, None] * v_last[:, None, :]  # [B, T, 2]
        return cv[:, None] + offsets, self.scores(trunk), frame

    def modes_and_scores(self, scenes: Scenes) -> tuple[Tensor, Tensor]:
        """All modes in index order, world frame ``[B, M, T, 2]``, and their probabilities ``[B, M]``."""
        local, logits, frame = self._forward(scenes)
        return frame.positions_to_world(local), torch.softmax(logits, dim=-1)

    def sample(self, scenes: Scenes, k: int, generator: torch.Generator | None = None) -> Tensor:
        if k < 1:
            raise ValueError(f"MultiModal.sample: expected k >= 1, got {k}")
        local, logits, frame = self._forward(scenes)
        if self.order == "score":
            idx = logits.argsort(dim=-1, descending=True)
            local = local.gather(1, idx[:, :, None, None].expand_as(local))
        j = torch.arange(k, device=local.device) % self.modes
        return frame.positions_to_world(local[:, j])

    def loss(self, scenes: Scenes) -> Tensor:
        local, logits, frame = self._forward(scenes)
        y, mask = feat.future_local(scenes, frame, self.horizon)
        T = y.shape[1]
        local = local[:, :, :T]
        err = torch.linalg.vector_norm(local - y[:, None].to(local.dtype), dim=-1)  # [B, M, T]
        m = mask.to(local.dtype)
        steps = m.sum(dim=1).clamp(min=1)
        ade = (err * m[:, None]).sum(-1) / steps[:, None]  # [B, M]
        best = ade.detach().argmin(dim=1)
        has = mask.any(dim=1)
        per = (
            ade.gather(1, best[:, None])[:, 0]
            + self.score_weight * F.cross_entropy(logits, best, reduction="none")
            + self.relax * ade.mean(dim=1)
        )
        return torch.where(has, per, torch.zeros_like(per)).sum() / has.sum().clamp(min=1)

"""A conditional VAE with a discrete latent and unicycle decoding, in the spirit of Trajectron++.

Salzmann et al., "Trajectron++: Dynamically-feasible trajectory forecasting with heterogeneous
data", ECCV 2020: a recurrent history encoder, an encoder of the neighbours, a discrete latent
``z`` with a learned prior ``p(z|x)`` and a posterior ``q(z|x, y)`` used in training, and a
decoder whose outputs are controls of a dynamics model, so every sample is dynamically feasible.
"""

from __future__ import annotations

from typing import Any, TypedDict

import torch
from torch import Tensor, nn

from trajectories.predictors import features as feat
from trajectories.predictors.base import Predictor, register
from trajectories.scene import Scenes

__all__ = ["CVAE", "Encoding"]


class Encoding(TypedDict):
    """What :meth:`CVAE.encode` returns: the target frame, the initial state ``theta0 [B]``,
    ``v0 [B]`` and the context ``c [B, hidden]``."""

    frame: feat.TargetFrame
    theta0: Tensor
    v0: Tensor
    c: Tensor


class NeighbourEncoder(nn.Module):
    """Shared GRU over each other agent's features, attention-pooled with the target as query.

    Input: ``features [B, N, H, F]``, ``valid [B, N]``, ``query [B, Q]``. Output ``[B, hidden]``,
    0 for a scene without any observed neighbour (N may be 0).
    """

    def __init__(self, in_features: int, hidden: int, query: int) -> None:
        super().__init__()
        self.hidden = hidden
        self.gru = nn.GRU(in_features, hidden, batch_first=True)
        self.query = nn.Linear(query, hidden)

    def forward(self, x: Tensor, valid: Tensor, query: Tensor) -> Tensor:
        B, N, H, Fn = x.shape
        if N == 0:
            return query.new_zeros(B, self.hidden)
        _, h = self.gru(x.reshape(B * N, H, Fn))
        h = h[-1].view(B, N, self.hidden)
        score = (h * self.query(query)[:, None]).sum(-1) / self.hidden**0.5  # [B, N]
        score = score.masked_fill(~valid, float("-inf"))
        any_valid = valid.any(dim=1, keepdim=True)
        weight = torch.softmax(torch.where(any_valid, score, torch.zeros_like(score)), dim=1)
        weight = torch.where(valid, weight, torch.zeros_like(weight))
        return (weight[..., None] * h).sum(dim=1)


@register
class CVAE(Predictor):
    """CVAE with a discrete latent, decoding unicycle controls (acceleration, curvature).

    Encoder: a GRU over the target's derived history (velocities, accelerations, heading in the
    target frame of :mod:`trajectories.predictors.features`), a neighbour encoder (a shared GRU
    per other agent, attention-pooled; masked where an agent is missing, any number of agents),
    plus the frame context and the speed at time 0, mixed into a context vector ``c``.

    Latent: ``z`` in ``{0..latents-1}``, prior ``p(z|c)`` and posterior ``q(z|c, y)`` (``y``: the
    target's future, encoded by a GRU), both categorical. The training loss is the negative ELBO
    per future step, computed *exactly* by decoding every latent value:
    ``sum_z q(z) NLL(y | c, z) + beta * max(KL(q || p), free_bits)``, with an isotropic Gaussian
    likelihood per step whose standard deviation per future step is learned (floor ``min_std``).

    Decoder: a GRU over the horizon (input: latent embedding and context at every step) outputs
    controls ``a = a_max tanh(.)`` (m/s^2) and ``kappa = kappa_max tanh(.)`` (1/m), integrated
    through :meth:`trajectories.dynamics.Unicycle.forward` from the target's state at time 0
    (position, heading and speed from the last observed steps, differentiably; see
    :func:`~trajectories.predictors.features.initial_state`). Zero controls give constant
    velocity. Output is rotated back to the world frame.

    ``sample(scenes, k, generator)`` draws k i.i.d. latents from the prior with
    ``torch.multinomial(..., generator=generator)`` and decodes them: ``[B, k, T, 2]``,
    differentiable with respect to ``scenes.past``. ``mode(scenes)`` decodes the most likely
    latent, ``[B, 1, T, 2]``.
    """

    name = "cvae"
    horizon: int

    def __init__(
        self,
        horizon: int = 12,
        hidden: int = 64,
        neighbour_hidden: int = 32,
        latents: int = 12,
        latent_dim: int = 16,
        a_max: float = 4.0,
        kappa_max: float = 0.5,
        kl_weight: float = 1.0,
        free_bits: float = 0.0,
        min_std: float = 0.02,
        v_min: float = 0.25,
    ) -> None:
        super().__init__()
        if horizon < 1 or latents < 1 or hidden < 1:
            raise ValueError(
                f"CVAE: expected horizon, latents, hidden >= 1, got {horizon}, {latents}, {hidden}"
            )
        if not (a_max > 0 and kappa_max > 0):
            raise ValueError(f"CVAE: expected a_max, kappa_max > 0, got {a_max}, {kappa_max}")
        self.horizon = int(horizon)
        self.hidden = int(hidden)
        self.neighbour_hidden = int(neighbour_hidden)
        self.latents = int(latents)
        self.latent_dim = int(latent_dim)
        self.a_max = float(a_max)
        self.kappa_max = float(kappa_max)
        self.kl_weight = float(kl_weight)
        self.free_bits = float(free_bits)
        self.min_std = float(min_std)
        self.v_min = float(v_min)

        self.history = nn.GRU(feat.TARGET_FEATURES, hidden, batch_first=True)
        self.neighbours = NeighbourEncoder(feat.AGENT_FEATURES, neighbour_hidden, hidden)
        ctx_in = hidden + neighbour_hidden + feat.CONTEXT_FEATURES + 1
        self.context = nn.Sequential(
            nn.Linear(ctx_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU()
        )
        self.prior = nn.Linear(hidden, latents)
        self.future = nn.GRU(5, hidden, batch_first=True)
        self.posterior = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.ReLU(), nn.Linear(hidden, latents))
        self.embed = nn.Embedding(latents, latent_dim)
        self.dec_init = nn.Linear(hidden + latent_dim, hidden)
        self.decoder = nn.GRU(hidden + latent_dim + 1, hidden, batch_first=True)
        self.controls = nn.Linear(hidden, 2)
        nn.init.normal_(self.controls.weight, std=1e-3)
        nn.init.zeros_(self.controls.bias)
        self.log_std = nn.Parameter(torch.full((self.horizon,), float(torch.log(torch.tensor(0.3)))))

    def config(self) -> dict[str, Any]:
        return {
            "horizon": self.horizon,
            "hidden": self.hidden,
            "neighbour_hidden": self.neighbour_hidden,
            "latents": self.latents,
            "latent_dim": self.latent_dim,
            "a_max": self.a_max,
            "kappa_max": self.kappa_max,
            "kl_weight": self.kl_weight,
            "free_bits": self.free_bits,
            "min_std": self.min_std,
            "v_min": self.v_min,
        }

    # ------------------------------------------------------------------ encoder
    def _dtype(self) -> torch.dtype:
        return self.prior.weight.dtype

    def encode(self, scenes: Scenes) -> Encoding:
        """Frame, initial state (theta0, v0 [B]) and context ``c [B, hidden]``."""
        frame = feat.target_frame(scenes, v_min=self.v_min)
        theta0, v0 = feat.initial_state(scenes, frame, v_min=self.v_min)
        dtype = self._dtype()
        x = feat.target_features(scenes, frame).to(dtype)
        _, h = self.history(x)
        h = h[-1]
        nb_feats, _, nb_valid = feat.agent_features(scenes, frame, feat.other_agents(scenes))
        nb = self.neighbours(nb_feats.to(dtype), nb_valid, h)
        ctx = torch.cat(
            [
                h,
                nb,
                feat.context_features(scenes, frame).to(dtype),
                feat.scaled(v0, feat.VEL_SCALE).to(dtype)[:, None],
            ],
            dim=-1,
        )
        return {"frame": frame, "theta0": theta0, "v0": v0, "c": self.context(ctx)}

    def decode(self, c: Tensor, z: Tensor, theta0: Tensor, v0: Tensor, dt: float) -> Tensor:
        """Local future positions ``[B, M, T, 2]`` for latents ``z [B, M]`` (long)."""
        B, M = z.shape
        T = self.horizon
        e = self.embed(z)  # [B, M, E]
        cz = torch.cat([c[:, None].expand(-1, M, -1), e], dim=-1).reshape(B * M, -1)
        h0 = torch.tanh(self.dec_init(cz))[None]
        t = torch.linspace(0.0, 1.0, T, device=c.device, dtype=c.dtype)
        inp = torch.cat([cz[:, None].expand(-1, T, -1), t[None, :, None].expand(B * M, T, 1)], dim=-1)
        out, _ = self.decoder(inp, h0.contiguous())
        raw = torch.tanh(self.controls(out))  # [B*M, T, 2]
        u = torch.stack([self.a_max * raw[..., 0], self.kappa_max * raw[..., 1]], dim=-1)
        th = theta0.to(u.dtype).repeat_interleave(M)
        v = v0.to(u.dtype).repeat_interleave(M)
        return feat.unicycle_rollout(th, v, u, dt).view(B, M, T, 2)

    # ------------------------------------------------------------------ interface
    def prior_logits(self, scenes: Scenes) -> Tensor:
        """Logits of ``p(z | x)``, ``[B, latents]``."""
        return self.prior(self.encode(scenes)["c"])

    def sample(self, scenes: Scenes, k: int, generator: torch.Generator | None = None) -> Tensor:
        if k < 1:
            raise ValueError(f"CVAE.sample: expected k >= 1, got {k}")
        enc = self.encode(scenes)
        probs = torch.softmax(self.prior(enc["c"]), dim=-1)
        z = torch.multinomial(probs.detach().cpu().double(), k, replacement=True, generator=generator)
        return self._to_world(enc, z.to(probs.device), scenes.dt)

    def mode(self, scenes: Scenes) -> Tensor:
        """The most likely latent's trajectory, ``[B, 1, T, 2]``."""
        enc = self.encode(scenes)
        z = self.prior(enc["c"]).argmax(dim=-1, keepdim=True)
        return self._to_world(enc, z, scenes.dt)

    def _to_world(self, enc: Encoding, z: Tensor, dt: float) -> Tensor:
        local = self.decode(enc["c"], z, enc["theta0"], enc["v0"], dt)
        return enc["frame"].positions_to_world(local)

    def _future_encoding(self, y: Tensor, mask: Tensor, dt: float) -> Tensor:
        prev = torch.cat([torch.zeros_like(y[:, :1]), y[:, :-1]], dim=1)
        ok = mask & torch.cat([torch.ones_like(mask[:, :1]), mask[:, :-1]], dim=1)
        v = torch.where(ok[..., None], (y - prev) / dt, torch.zeros_like(y))
        m = mask.to(y.dtype)[..., None]
        x = torch.cat([feat.scaled(y, feat.POS_SCALE), feat.scaled(v, feat.VEL_SCALE), m], dim=-1) * m
        _, h = self.future(x)
        return h[-1]

    def loss(self, scenes: Scenes) -> Tensor:
        enc = self.encode(scenes)
        c = enc["c"]
        y, mask = feat.future_local(scenes, enc["frame"], self.horizon)
        y = y.to(c.dtype)
        T = y.shape[1]
        B = c.shape[0]
        log_p = torch.log_softmax(self.prior(c), dim=-1)
        log_q = torch.log_softmax(
            self.posterior(torch.cat([c, self._future_encoding(y, mask, scenes.dt)], -1)), -1
        )
        z = torch.arange(self.latents, device=c.device).expand(B, -1)
        pred = self.decode(c, z, enc["theta0"], enc["v0"], scenes.dt)[:, :, :T]  # [B, Z, T, 2]
        std = torch.exp(self.log_std[:T]).clamp(min=self.min_std)  # [T]
        sq = ((pred - y[:, None]) ** 2).sum(-1)  # [B, Z, T]
        nll_t = sq / (2 * std**2) + 2 * torch.log(std)  # 2-D isotropic Gaussian (up to a constant)
        m = mask.to(c.dtype)
        steps = m.sum(dim=1).clamp(min=1)
        nll = (nll_t * m[:, None]).sum(-1) / steps[:, None]  # [B, Z], per future step
        q = log_q.exp()
        recon = (q * nll).sum(-1)
        kl = (q * (log_q - log_p)).sum(-1)  # [B]
        kl = torch.clamp(kl, min=self.free_bits) if self.free_bits > 0 else kl
        has = mask.any(dim=1)
        total = recon + self.kl_weight * kl / steps
        return torch.where(has, total, torch.zeros_like(total)).sum() / has.sum().clamp(min=1)

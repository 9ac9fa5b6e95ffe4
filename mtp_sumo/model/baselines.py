"""Baselines of the paper's Table 1: GRU (no graph), constant velocity, and an MFP-style model.

(MTP-fc, MTP without its GRU, is :class:`mtp_sumo.model.mtp.MTPTrajectory` with
``recurrent=False``.) Shapes as in :mod:`mtp_sumo.model.mtp`: positions ``(B, N, T, 2)`` in
metres, predictions ``(B, N, F, 2)``; multi-future models return ``(B, K, N, F, 2)``.

GRU. One GRU over the concatenated states of all agents (x, y, dx, dy each, normalised), the mode
(embedded winding classes of all edges, destinations of all nodes) concatenated into the input
embedding, the GRU input and the decoder; decodes all agents' next displacements; the same
student-forced rollout as MTP. Its mode predictor is the same beta-VAE-like structure: the GRU
over the sequence, one Gaussian z (size ``latent``) per step, F_cn from z to every edge's and
node's logits.

MFP (Tang & Salakhutdinov, NeurIPS 2019), after DESIGN.md section 4:

* every agent's history in its own local frame (origin its last observed position, x along its
  last heading), embedded and encoded by a per-agent GRU (``mfp_encoder`` units);
* attention of each agent over its neighbours' encodings (projected to ``mfp_neighbour``) together
  with their relative positions (attention embedding ``mfp_attention``);
* a softmax over K latent modes per agent (the prior) from the encoding and the attention context;
* K decoder heads (GRU, ``mfp_decoder`` units), head k rolling out *all* agents with the same k (one
  joint future per k), interactively: each step's input carries the neighbours' current positions
  and displacements in the agent's frame (ground truth during training, "classmate forcing"; the
  head's own predictions at test time);
* outputs a bivariate Gaussian over each agent's position per step; training is EM-like: the
  posterior over k per agent (no gradient) from each head's likelihood and the prior, loss
  ``sum_k post_k NLL_k + KL(post || prior)``.

Deviation: no temporal subsampling (the released MFP subsampled by 2); the K heads are one batched
GRU with per-head weights.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from mtp_sumo.model.graph import N_DEST, N_WIND, NODE_DIM, CompleteGraph, mlp, node_features
from mtp_sumo.model.mtp import ModeEmbedding, ModelConfig, ModePredictor, trajectory_mse


class ConstantVelocity(nn.Module):
    """Every agent keeps its last per-step displacement: one future, ``(B, 1, N, F, 2)``."""

    def __init__(self, future: int = 25):
        super().__init__()
        self.future = future

    def forward(self, past_xy: Tensor) -> Tensor:
        vel = past_xy[:, :, -1] - past_xy[:, :, -2]
        k = torch.arange(1, self.future + 1, dtype=past_xy.dtype, device=past_xy.device)
        return (past_xy[:, :, -1:, :] + k[None, None, :, None] * vel[:, :, None, :]).unsqueeze(1)


def _flat_nodes(xy: Tensor, cfg: ModelConfig) -> Tensor:
    """``(B, N, T, 2)`` -> ``(B, T, N * 4)`` normalised x, y, dx, dy of all agents."""
    nodes = node_features(xy, cfg.pos_scale, cfg.disp_scale)
    return nodes.reshape(nodes.shape[0], nodes.shape[1], -1)


class GRUTrajectory(nn.Module):
    """Mode-conditioned GRU over the joint state of all agents (no graph)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        n, e, c, h = cfg.n_agents, cfg.n_agents * (cfg.n_agents - 1), cfg.cond_embed, cfg.hidden
        self.cond = ModeEmbedding(c)
        d_cond = (n + e) * c
        self.embed = mlp(n * NODE_DIM + d_cond, h, h)
        self.gru = nn.GRUCell(h + d_cond, cfg.recurrent)
        self.decode = mlp(cfg.recurrent + d_cond, h, n * 2)
        nn.init.zeros_(self.decode[-1].weight)  # residual output (change of displacement), as in MTP
        nn.init.zeros_(self.decode[-1].bias)
        self.graph = CompleteGraph(n)

    def _step(self, state: Tensor, hidden: Tensor, cond: Tensor) -> tuple[Tensor, Tensor]:
        x = self.embed(torch.cat([state, cond], -1))
        hidden = self.gru(torch.cat([x, cond], -1), hidden)
        disp = self.decode(torch.cat([hidden, cond], -1))
        return disp.reshape(state.shape[0], self.cfg.n_agents, 2), hidden

    def forward(self, past_xy: Tensor, edge_classes: Tensor, destinations: Tensor,
                future: int | None = None, fast: bool = False) -> Tensor:
        cfg = self.cfg
        future = future or cfg.future
        b = past_xy.shape[0]
        ce, cv = self.cond(edge_classes, destinations)
        cond = torch.cat([ce.reshape(b, -1), cv.reshape(b, -1)], -1)
        states = _flat_nodes(past_xy, cfg)
        hidden = past_xy.new_zeros(b, cfg.recurrent)
        for t in range(past_xy.shape[2]):
            delta, hidden = self._step(states[:, t], hidden, cond)
        disp = states[:, -1].reshape(b, cfg.n_agents, NODE_DIM)[..., 2:] + delta  # residual, as in MTP
        pos = past_xy[:, :, -1]
        out = []
        for k in range(future):
            pos = pos + disp * cfg.disp_scale
            out.append(pos)
            if k + 1 == future:
                break
            state = torch.cat([pos / cfg.pos_scale, disp], -1).reshape(b, -1)
            delta, hidden = self._step(state, hidden, cond)
            disp = disp + delta
        return torch.stack(out, 2)

    def loss(self, xy: Tensor, edge_classes: Tensor, destinations: Tensor) -> tuple[Tensor, Tensor]:
        p = self.cfg.past
        pred = self(xy[:, :, :p], edge_classes, destinations, xy.shape[2] - p)
        return trajectory_mse(pred, xy[:, :, p:]), pred


class GRUModePredictor(ModePredictor):
    """GRU over the joint state -> one Gaussian z per step -> F_cn -> all edges' and nodes' logits."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        n, h = cfg.n_agents, cfg.hidden
        self.n_edges = n * (n - 1)
        self.embed = mlp(n * NODE_DIM, h, h)
        self.gru = nn.GRU(h, cfg.recurrent, batch_first=True)
        self.gauss = nn.Linear(cfg.recurrent, 2 * cfg.latent)
        self.cn = mlp(cfg.latent, h, self.n_edges * N_WIND + n * N_DEST)

    def latent_steps(self, xy: Tensor, first: int) -> list[tuple[Tensor, Tensor]]:
        out, _ = self.gru(self.embed(_flat_nodes(xy, self.cfg)))
        mu, lv = self.gauss(out[:, first:]).chunk(2, -1)
        return [(mu, lv.clamp(-8.0, 8.0))]

    def decode(self, zs: list[Tensor]) -> tuple[Tensor, Tensor]:
        logits = self.cn(zs[0])
        lead = logits.shape[:-1]
        k = self.n_edges * N_WIND
        return (logits[..., :k].reshape(*lead, self.n_edges, N_WIND),
                logits[..., k:].reshape(*lead, self.cfg.n_agents, N_DEST))


class MultiGRUCell(nn.Module):
    """K independent GRU cells applied at once: input ``(K, M, I)``, state ``(K, M, H)``."""

    def __init__(self, k: int, d_in: int, d_hidden: int):
        super().__init__()
        bound = 1.0 / math.sqrt(d_hidden)
        self.w_ih = nn.Parameter(torch.empty(k, d_in, 3 * d_hidden).uniform_(-bound, bound))
        self.w_hh = nn.Parameter(torch.empty(k, d_hidden, 3 * d_hidden).uniform_(-bound, bound))
        self.b_ih = nn.Parameter(torch.empty(k, 1, 3 * d_hidden).uniform_(-bound, bound))
        self.b_hh = nn.Parameter(torch.empty(k, 1, 3 * d_hidden).uniform_(-bound, bound))

    def forward(self, x: Tensor, h: Tensor) -> Tensor:
        gi = torch.baddbmm(self.b_ih, x, self.w_ih)
        gh = torch.baddbmm(self.b_hh, h, self.w_hh)
        ir, iz, in_ = gi.chunk(3, -1)
        hr, hz, hn = gh.chunk(3, -1)
        r = torch.sigmoid(ir + hr)
        z = torch.sigmoid(iz + hz)
        n = torch.tanh(in_ + r * hn)
        return (1.0 - z) * n + z * h


def _rotation(heading: Tensor) -> Tensor:
    """``(...)`` headings -> ``(..., 2, 2)`` matrices taking global vectors into the local frame."""
    c, s = torch.cos(heading), torch.sin(heading)
    return torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], -2)


class MFP(nn.Module):
    """Multiple Futures Prediction with K joint futures from discrete latent modes."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        n, k = cfg.n_agents, cfg.mfp_modes
        self.graph = CompleteGraph(n)
        self.in_embed = nn.Linear(4, cfg.mfp_embed)
        self.encoder = nn.GRU(cfg.mfp_embed, cfg.mfp_encoder, batch_first=True)
        self.nbr = nn.Linear(cfg.mfp_encoder, cfg.mfp_neighbour)
        d_ctx = cfg.mfp_neighbour + 2
        self.query = nn.Linear(cfg.mfp_encoder, cfg.mfp_attention)
        self.key = nn.Linear(d_ctx, cfg.mfp_attention)
        d_enc = cfg.mfp_encoder + d_ctx
        self.prior = nn.Linear(d_enc, k)
        self.init_h = nn.Parameter(torch.randn(k, d_enc, cfg.mfp_decoder) / math.sqrt(d_enc))
        self.dyn = nn.Linear(4, cfg.mfp_neighbour)
        self.dec_embed = nn.Linear(4 + cfg.mfp_neighbour, cfg.mfp_embed)
        self.decoder = MultiGRUCell(k, cfg.mfp_embed + d_enc, cfg.mfp_decoder)
        self.out_w = nn.Parameter(torch.randn(k, cfg.mfp_decoder, 5) * 0.01)
        self.out_b = nn.Parameter(torch.zeros(k, 1, 5))
        rec = self.graph.receivers.tolist()
        self.register_buffer("incoming", torch.tensor([[e for e, r in enumerate(rec) if r == i] for i in range(n)],
                                                      dtype=torch.long), persistent=False)

    # -- frames ---------------------------------------------------------------------------------
    def _frames(self, past_xy: Tensor, heading: Tensor) -> tuple[Tensor, Tensor]:
        """Origins ``(B, N, 2)`` (last positions) and rotations ``(B, N, 2, 2)`` (global -> local)."""
        return past_xy[:, :, -1], _rotation(heading[:, :, -1])

    def _encode(self, past_xy: Tensor, origin: Tensor, rot: Tensor) -> Tensor:
        cfg = self.cfg
        b, n, p, _ = past_xy.shape
        local = torch.einsum("bnij,bntj->bnti", rot, past_xy - origin[:, :, None])
        disp = torch.cat([local[:, :, 1:2] - local[:, :, :1], local[:, :, 1:] - local[:, :, :-1]], 2)
        x = torch.cat([local / cfg.pos_scale, disp / cfg.disp_scale], -1)
        _, h = self.encoder(torch.relu(self.in_embed(x.reshape(b * n, p, 4))))
        h = h[0].reshape(b, n, -1)  # (B, N, enc)
        # attention over neighbours: their encodings (projected) and positions in my frame
        senders, receivers = self.graph.senders, self.graph.receivers
        rel = torch.einsum("beij,bej->bei", rot[:, receivers], origin[:, senders] - origin[:, receivers])
        ctx_in = torch.cat([self.nbr(h)[:, senders], rel / cfg.pos_scale], -1)  # (B, E, d_ctx)
        score = (self.query(h)[:, receivers] * self.key(ctx_in)).sum(-1) / math.sqrt(cfg.mfp_attention)
        # edges (s, r) are in ordered_pairs order; regroup them by receiver: (B, N, N-1)
        inc = self.incoming
        score = score[:, inc]
        alpha = torch.softmax(score, -1)
        ctx = (alpha.unsqueeze(-1) * ctx_in[:, inc]).sum(2)  # (B, N, d_ctx)
        return torch.cat([h, ctx], -1)

    def _neighbour_state(self, pos: Tensor, disp: Tensor, rot: Tensor) -> Tensor:
        """Mean over neighbours of an embedding of their position and displacement in my frame.

        ``pos``, ``disp`` ``(K, B, N, 2)`` global; ``rot`` ``(B, N, 2, 2)`` -> ``(K, B, N, nbr)``.
        """
        cfg = self.cfg
        s, r = self.graph.senders, self.graph.receivers
        rel_p = torch.einsum("beij,kbej->kbei", rot[:, r], pos[:, :, s] - pos[:, :, r]) / cfg.pos_scale
        rel_d = torch.einsum("beij,kbej->kbei", rot[:, r], disp[:, :, s]) / cfg.disp_scale
        emb = torch.relu(self.dyn(torch.cat([rel_p, rel_d], -1)))  # (K, B, E, nbr)
        return torch.matmul(self.graph.incoming_mean, emb)

    def forward(self, past_xy: Tensor, heading: Tensor, future_xy: Tensor | None = None
                ) -> tuple[Tensor, Tensor, Tensor]:
        """Roll out all K heads.

        Args:
            past_xy ``(B, N, P, 2)`` m; heading ``(B, N, P)`` rad; future_xy ``(B, N, F, 2)``: ground
            truth for classmate forcing (training), None at test time.
        Returns:
            means ``(B, K, N, F, 2)`` global m, Gaussian params ``(B, K, N, F, 3)`` (log sigma x, log
            sigma y in the local frame, rho), prior log-probabilities ``(B, N, K)``.
        """
        cfg = self.cfg
        b, n = past_xy.shape[:2]
        k_modes = cfg.mfp_modes
        steps = future_xy.shape[2] if future_xy is not None else cfg.future
        origin, rot = self._frames(past_xy, heading)
        enc = self._encode(past_xy, origin, rot)  # (B, N, d_enc)
        log_prior = torch.log_softmax(self.prior(enc), -1)
        m = b * n
        enc_k = enc.reshape(1, m, -1).expand(k_modes, m, -1)
        h = torch.tanh(torch.bmm(enc_k, self.init_h))  # (K, M, dec)
        pos = origin.unsqueeze(0).expand(k_modes, b, n, 2)  # global
        disp = (past_xy[:, :, -1] - past_xy[:, :, -2]).unsqueeze(0).expand(k_modes, b, n, 2)
        rot_t = rot.transpose(-1, -2)  # local -> global
        means, sig = [], []
        for t in range(steps):
            if future_xy is not None and t > 0:  # classmate forcing: neighbours at their true state
                nb_pos = future_xy[:, :, t - 1].unsqueeze(0).expand(k_modes, b, n, 2)
                prev = future_xy[:, :, t - 2] if t > 1 else past_xy[:, :, -1]
                nb_disp = (future_xy[:, :, t - 1] - prev).unsqueeze(0).expand(k_modes, b, n, 2)
            else:
                nb_pos, nb_disp = pos, disp
            nbr = self._neighbour_state(nb_pos, nb_disp, rot)  # (K, B, N, nbr)
            own_p = torch.einsum("bnij,kbnj->kbni", rot, pos - origin) / cfg.pos_scale
            own_d = torch.einsum("bnij,kbnj->kbni", rot, disp) / cfg.disp_scale
            x = torch.relu(self.dec_embed(torch.cat([own_p, own_d, nbr], -1))).reshape(k_modes, m, -1)
            h = self.decoder(torch.cat([x, enc_k], -1), h)
            o = torch.baddbmm(self.out_b, h, self.out_w).reshape(k_modes, b, n, 5)
            d_local = o[..., :2] * cfg.disp_scale
            disp = torch.einsum("bnij,kbnj->kbni", rot_t, d_local)
            pos = pos + disp
            means.append(pos)
            sig.append(torch.cat([o[..., 2:4].clamp(-5.0, 5.0), torch.tanh(o[..., 4:5]) * 0.95], -1))
        mean = torch.stack(means, 3).permute(1, 0, 2, 3, 4)  # (B, K, N, F, 2)
        params = torch.stack(sig, 3).permute(1, 0, 2, 3, 4)
        return mean, params, log_prior

    def nll(self, mean: Tensor, params: Tensor, target: Tensor, rot: Tensor) -> Tensor:
        """Bivariate-Gaussian NLL per agent and head summed over steps: ``(B, K, N)``."""
        err = torch.einsum("bnij,bkntj->bknti", rot, target.unsqueeze(1) - mean)  # local frame
        lsx, lsy, rho = params[..., 0], params[..., 1], params[..., 2]
        zx, zy = err[..., 0] * torch.exp(-lsx), err[..., 1] * torch.exp(-lsy)
        one_m_r2 = 1.0 - rho ** 2
        q = (zx ** 2 + zy ** 2 - 2.0 * rho * zx * zy) / one_m_r2
        nll = 0.5 * q + lsx + lsy + 0.5 * torch.log(one_m_r2) + math.log(2 * math.pi)
        return nll.sum(-1)

    def loss(self, xy: Tensor, heading: Tensor) -> tuple[Tensor, dict]:
        """EM-like loss on whole windows ``(B, N, P + F, 2)``; metrics include min-over-K ADE (m)."""
        p = self.cfg.past
        past, fut = xy[:, :, :p], xy[:, :, p:]
        mean, params, log_prior = self(past, heading[:, :, :p], fut)
        _, rot = self._frames(past, heading[:, :, :p])
        nll = self.nll(mean, params, fut, rot)  # (B, K, N)
        nll_k = nll.permute(0, 2, 1)  # (B, N, K)
        with torch.no_grad():
            post = torch.softmax(log_prior - nll_k, -1)
        kl = (post * (torch.log(post.clamp_min(1e-12)) - log_prior)).sum(-1)
        steps = fut.shape[2]
        loss = ((post * nll_k).sum(-1) + kl).mean() / steps
        with torch.no_grad():
            ade = torch.linalg.norm(mean - fut.unsqueeze(1), dim=-1).mean((-1, -2)).min(1).values.mean()
        return loss, {"min_ade_m": float(ade)}

    def predict(self, past_xy: Tensor, heading: Tensor) -> tuple[Tensor, Tensor]:
        """Test time: K joint futures ``(B, K, N, F, 2)`` and their probabilities ``(B, K)`` (the
        product of the agents' priors, renormalised)."""
        mean, _, log_prior = self(past_xy, heading)
        return mean, torch.softmax(log_prior.sum(1), -1)

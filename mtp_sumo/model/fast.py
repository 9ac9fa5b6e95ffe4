"""Compiled inference of MTP and MTP-fc: the same functions as the torch modules, as numba kernels.

Why: at inference the models run tiny matrices (2-4 agents, width 30) through about 55 sequential
graph steps per prediction (15 history steps of the mode predictor, then 15 history + 24 future steps
of the reconstruction). In PyTorch, eager or TorchScript, nearly all of that time is the fixed cost
of each of about 3,000 small ops, not arithmetic (``benchmarks/prediction_latency.py --backend``
measures it). Here each pass is one compiled loop nest: no per-op dispatch, no allocation per op
beyond small row buffers.

What: :class:`FastMTP` copies the weights of a checkpoint's ``mode`` and ``trajectory`` modules (float64)
and runs

* :meth:`FastMTP.history_params` = ``MTPModePredictor.history_params`` (the Gaussian of the latent mode
  at the last history step);
* :meth:`FastMTP.reconstruct` = ``MTPTrajectory.forward`` (the mode-conditioned future positions).

The functions are those of :mod:`mtp_sumo.model.graph` and :mod:`mtp_sumo.model.mtp` step for step
(their docstrings give the equations); the only differences are float64 arithmetic and the order of
the sums, so outputs agree with the float32 torch modules to float32 rounding (tested: <= 1e-5 m).
Training never uses this module; the torch modules stay the single definition of the model.

Layout: a batch of B complete graphs with N nodes and E = N(N-1) edges is stored flat: node rows
``b * N + i``, edge rows ``b * E + k`` (edge k = sender ``s_k`` -> receiver ``r_k``, the order of
:func:`mtp_sumo.topology.ordered_pairs`), global rows ``b``.

numba compiles the kernels on first use (about half a minute) and caches the machine code beside this
file (``__pycache__``), so later processes load it in about a second.
"""

from __future__ import annotations

from collections import namedtuple

import numpy as np
from numba import njit
from torch import nn

from mtp_sumo.model.graph import GraphDecoder, GraphEncoder, GraphNetBlock, RecurrentGraphBlock

# Weights, as numba-friendly (nested) named tuples of float64 arrays. A linear layer is a tuple
# (W^T (d_in, d_out), bias (d_out,)), zeros where the torch layer has no bias; a LayerNorm (gain, bias).
Block = namedtuple("Block", "e_edge e_node e_glob e_ln e_out v1 v_ln v2 u1 u_ln u2")
Core = namedtuple("Core", "e_edge e_node e_glob e_hh v_ih v_hh u_ih u_hh read_e read_v read_u")
Encoder = namedtuple("Encoder", "embed_e embed_v block")
Decoder = namedtuple("Decoder", "embed_e embed_v embed_u block head")
Topology = namedtuple("Topology", "n senders receivers")

LN_EPS = 1e-5  #: torch.nn.LayerNorm's default, checked when weights are copied
DTYPE = np.float64  #: the arithmetic: float64 is closer to exact and, at these sizes, only about 15% slower than float32 here


# ---------------------------------------------------------------- primitives (rows x features) ---

@njit(cache=True, error_model="numpy")
def _linear(x, layer):
    """``x @ W^T + b`` with ``layer = (W^T (d_in, d_out), b)``: one BLAS gemm (numba's ``np.dot``, through
    SciPy's BLAS), which at these sizes is 2-3x faster than a compiled triple loop."""
    wt, b = layer
    if x.shape[1] == 0:  # a zero-width input (no conditioning): the bias alone
        out = np.empty((x.shape[0], wt.shape[1]), DTYPE)
        out[:] = b
        return out
    out = np.dot(x, wt)
    for r in range(out.shape[0]):
        out[r] += b
    return out


@njit(cache=True, error_model="numpy", fastmath=True)
def _ln_relu(x, ln):
    """LayerNorm (biased variance, eps 1e-5) then ReLU, per row."""
    g, b = ln
    rows, d = x.shape
    out = np.empty_like(x)
    for r in range(rows):
        mean = 0.0
        for j in range(d):
            mean += x[r, j]
        mean /= d
        var = 0.0
        for j in range(d):
            var += (x[r, j] - mean) ** 2
        inv = 1.0 / np.sqrt(var / d + LN_EPS)
        for j in range(d):
            v = (x[r, j] - mean) * inv * g[j] + b[j]
            out[r, j] = v if v > 0.0 else 0.0
    return out


@njit(cache=True, error_model="numpy")
def _mlp(x, l1, ln, l2):
    """phi: Linear -> LayerNorm -> ReLU -> Linear."""
    return _linear(_ln_relu(_linear(x, l1), ln), l2)


@njit(cache=True, error_model="numpy")
def _cat(a, b):
    out = np.empty((a.shape[0], a.shape[1] + b.shape[1]), DTYPE)
    out[:, :a.shape[1]] = a
    out[:, a.shape[1]:] = b
    return out


@njit(cache=True, error_model="numpy")
def _per_node(globals_, n):
    """Global rows ``(B, D)`` repeated for each of the N nodes of their graph: ``(B * N, D)``."""
    out = np.empty((globals_.shape[0] * n, globals_.shape[1]), DTYPE)
    for b in range(globals_.shape[0]):
        for i in range(n):
            out[b * n + i] = globals_[b]
    return out


@njit(cache=True, error_model="numpy")
def _mean_rows(x, per):
    """Mean over each graph's consecutive ``per`` rows: ``(B * per, D)`` -> ``(B, D)``."""
    nb = x.shape[0] // per
    out = np.zeros((nb, x.shape[1]), DTYPE)
    for b in range(nb):
        for k in range(per):
            out[b] += x[b * per + k]
    return out * DTYPE(1.0 / per)


@njit(cache=True, error_model="numpy")
def _aggregate(edges, topo):
    """Mean over each node's incoming edges: ``(B * E, D)`` -> ``(B * N, D)``."""
    n, _, receivers = topo
    e = receivers.shape[0]
    nb = edges.shape[0] // e
    out = np.zeros((nb * n, edges.shape[1]), DTYPE)
    for b in range(nb):
        for k in range(e):
            out[b * n + receivers[k]] += edges[b * e + k]
    return out * DTYPE(1.0 / (n - 1))


@njit(cache=True, error_model="numpy")
def _edge_input(edges, nodes, globals_, ce, edge_layer, node_layer, glob_layer, topo):
    """:class:`~mtp_sumo.model.graph.EdgeInput`: ``Linear(cat(e, w)) + P_s v_s + P_r v_r + P_u u``."""
    n, senders, receivers = topo
    e = senders.shape[0]
    x = _linear(_cat(edges, ce), edge_layer)
    d = x.shape[1]
    pv = _linear(nodes, node_layer)  # (B * N, 2d): sender part, receiver part
    pu = _linear(globals_, glob_layer)
    for b in range(globals_.shape[0]):
        for k in range(e):
            xr = x[b * e + k]
            ps, pr, pg = pv[b * n + senders[k]], pv[b * n + receivers[k]], pu[b]
            for j in range(d):
                xr[j] += ps[j] + pr[d + j] + pg[j]
    return x


@njit(cache=True, error_model="numpy")
def _block(nodes, edges, globals_, ce, cv, w, topo):
    """:class:`~mtp_sumo.model.graph.GraphNetBlock` (residual edge, node and global updates)."""
    n = topo[0]
    x = _edge_input(edges, nodes, globals_, ce, w.e_edge, w.e_node, w.e_glob, topo)
    edges2 = edges + _linear(_ln_relu(x, w.e_ln), w.e_out)
    node_in = _cat(_cat(_cat(_aggregate(edges2, topo), nodes), _per_node(globals_, n)), cv)
    nodes2 = nodes + _mlp(node_in, w.v1, w.v_ln, w.v2)
    glob_in = _cat(_cat(_mean_rows(edges2, topo[1].shape[0]), _mean_rows(nodes2, n)), globals_)
    globals2 = globals_ + _mlp(glob_in, w.u1, w.u_ln, w.u2)
    return nodes2, edges2, globals2


@njit(cache=True, error_model="numpy", fastmath=True, inline="always")
def _exp(x):
    """exp(x) for |x| <= 20 as (Taylor series of degree 12 at x/32)^32: only multiplications and additions,
    so that loops over it vectorise (libm's exp does not); relative error about 1e-11 (tested)."""
    y = x * (1.0 / 32.0)
    p = 1.0 + y * (1.0 + y * (1.0 / 2.0 + y * (1.0 / 6.0 + y * (1.0 / 24.0 + y * (1.0 / 120.0 + y * (
        1.0 / 720.0 + y * (1.0 / 5040.0 + y * (1.0 / 40320.0 + y * (1.0 / 362880.0 + y * (
            1.0 / 3628800.0 + y * (1.0 / 39916800.0 + y * (1.0 / 479001600.0))))))))))))
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    return p * p


@njit(cache=True, error_model="numpy", fastmath=True, inline="always")
def _sigmoid(x):
    x = np.minimum(np.maximum(x, -20.0), 20.0)  # beyond, sigmoid is 0 or 1 to within 2e-9
    return 1.0 / (1.0 + _exp(-x))


@njit(cache=True, error_model="numpy", fastmath=True, inline="always")
def _tanh(x):
    x = np.minimum(np.maximum(x, -10.0), 10.0)  # beyond, tanh is -1 or 1 to within 5e-9
    return 1.0 - 2.0 / (_exp(2.0 * x) + 1.0)


@njit(cache=True, error_model="numpy", fastmath=True)
def _gru(gates_in, gates_h, h):
    """GRU update from input and hidden gates ``(rows, 3R)`` in r, z, n order (torch's GRUCell)."""
    rows, size = h.shape
    out = np.empty_like(h)
    for r in range(rows):
        gi, gh, hr, o = gates_in[r], gates_h[r], h[r], out[r]
        for j in range(size):
            rg = _sigmoid(gi[j] + gh[j])
            zg = _sigmoid(gi[size + j] + gh[size + j])
            cand = _tanh(gi[2 * size + j] + rg * gh[2 * size + j])
            o[j] = cand + zg * (hr[j] - cand)
    return out


@njit(cache=True, error_model="numpy")
def _core(nodes, edges, globals_, hv, he, hu, ce, cv, w, topo):
    """:class:`~mtp_sumo.model.graph.RecurrentGraphBlock`: GRU cells as phi_e, phi_v, phi_u."""
    n = topo[0]
    gi = _edge_input(edges, nodes, globals_, ce, w.e_edge, w.e_node, w.e_glob, topo)
    he2 = _gru(gi, _linear(he, w.e_hh), he)
    node_in = _cat(_cat(_cat(_aggregate(he2, topo), nodes), _per_node(globals_, n)), cv)
    hv2 = _gru(_linear(node_in, w.v_ih), _linear(hv, w.v_hh), hv)
    glob_in = _cat(_cat(_mean_rows(he2, topo[1].shape[0]), _mean_rows(hv2, n)), globals_)
    hu2 = _gru(_linear(glob_in, w.u_ih), _linear(hu, w.u_hh), hu)
    return hv2, he2, hu2


@njit(cache=True, error_model="numpy")
def _modify(nodes, edges, globals_, hv, he, hu, w):
    """g_l1 = g_l0 + Linear(g_h) per element."""
    return nodes + _linear(hv, w.read_v), edges + _linear(he, w.read_e), globals_ + _linear(hu, w.read_u)


@njit(cache=True, error_model="numpy")
def _encode(node_attr, edge_attr, ce, cv, w, topo):
    """G_en: linear embeddings (the zero global embedded as zeros) then one block."""
    nb = node_attr.shape[0] // topo[0]
    nodes = _linear(node_attr, w.embed_v)
    edges = _linear(edge_attr, w.embed_e)
    return _block(nodes, edges, np.zeros((nb, nodes.shape[1]), DTYPE), ce, cv, w.block, topo)


@njit(cache=True, error_model="numpy")
def _decode(nodes, edges, globals_, ce, cv, w, topo):
    """G_de: embeddings, one block, the node head (change of the normalised displacement)."""
    v, _, _ = _block(_linear(nodes, w.embed_v), _linear(edges, w.embed_e), _linear(globals_, w.embed_u),
                     ce, cv, w.block, topo)
    return _linear(v, w.head)


@njit(cache=True, error_model="numpy")
def _graph_at(xy, t, pos_scale, disp_scale, topo):
    """Node ``(B * N, 4)`` and edge ``(B * E, 2)`` attributes of step t of ``xy (B, N, T, 2)`` (m), as
    :func:`~mtp_sumo.model.graph.graph_sequence`: the first step takes the second step's displacement."""
    n, senders, receivers = topo
    e = senders.shape[0]
    nb = xy.shape[0]
    tp = t - 1 if t > 0 else 0
    nodes = np.empty((nb * n, 4), DTYPE)
    edges = np.empty((nb * e, 2), DTYPE)
    for b in range(nb):
        for i in range(n):
            for c in range(2):
                nodes[b * n + i, c] = xy[b, i, t, c] / pos_scale
                nodes[b * n + i, 2 + c] = (xy[b, i, tp + 1, c] - xy[b, i, tp, c]) / disp_scale
        for k in range(e):
            for c in range(2):
                edges[b * e + k, c] = (xy[b, senders[k], t, c] - xy[b, receivers[k], t, c]) / pos_scale
    return nodes, edges


@njit(cache=True, error_model="numpy")
def _graph_of(pos, disp, pos_scale, topo):
    """The graph of current positions ``(B * N, 2)`` (m) and normalised displacements ``(B * N, 2)``."""
    n, senders, receivers = topo
    e = senders.shape[0]
    nb = pos.shape[0] // n
    nodes = np.empty((nb * n, 4), DTYPE)
    edges = np.empty((nb * e, 2), DTYPE)
    for r in range(nb * n):
        for c in range(2):
            nodes[r, c] = pos[r, c] / pos_scale
            nodes[r, 2 + c] = disp[r, c]
    for b in range(nb):
        for k in range(e):
            for c in range(2):
                edges[b * e + k, c] = (pos[b * n + senders[k], c] - pos[b * n + receivers[k], c]) / pos_scale
    return nodes, edges


@njit(cache=True, error_model="numpy")
def _embed(classes, table):
    """Embedding lookup: ``(B, K)`` class indices -> ``(B * K, C)`` rows."""
    nb, k = classes.shape
    out = np.empty((nb * k, table.shape[1]), DTYPE)
    for b in range(nb):
        for j in range(k):
            out[b * k + j] = table[classes[b, j]]
    return out


# ------------------------------------------------------------------------------- whole passes ---

@njit(cache=True, error_model="numpy")
def _step(node_attr, edge_attr, hv, he, hu, ce, cv, enc, core, core_fc, recurrent, read_out, topo):
    """One graph step: G_en, then G_re (and, with ``read_out``, g_l1 = g_l0 + Linear(g_h), which only the
    steps whose output is used need) or, for MTP-fc, the stateless block. Returns the latent graph and
    the hidden graph."""
    v, ee, u = _encode(node_attr, edge_attr, ce, cv, enc, topo)
    if recurrent:
        hv, he, hu = _core(v, ee, u, hv, he, hu, ce, cv, core, topo)
        if read_out:
            v, ee, u = _modify(v, ee, u, hv, he, hu, core)
    else:
        v, ee, u = _block(v, ee, u, ce, cv, core_fc, topo)
    return v, ee, u, hv, he, hu


@njit(cache=True, error_model="numpy")
def _history(past_xy, ce, cv, enc, core, core_fc, recurrent, pos_scale, disp_scale, topo):
    """The steps over the history ``past_xy (B, N, P, 2)`` from the zero hidden graph, read out at the last
    one (MTP-fc has no state: only the last history graph matters). Returns the last latent graph, the
    hidden graph and the last step's node attributes."""
    n = topo[0]
    e = topo[1].shape[0]
    nb, _, p, _ = past_xy.shape
    r = core.e_hh[0].shape[0] if recurrent else 0
    hv = np.zeros((nb * n, r), DTYPE)
    he = np.zeros((nb * e, r), DTYPE)
    hu = np.zeros((nb, r), DTYPE)
    for t in range(0 if recurrent else p - 1, p - 1):
        node_attr, edge_attr = _graph_at(past_xy, t, pos_scale, disp_scale, topo)
        _, _, _, hv, he, hu = _step(node_attr, edge_attr, hv, he, hu, ce, cv, enc, core, core_fc, recurrent,
                                    False, topo)
    node_attr, edge_attr = _graph_at(past_xy, p - 1, pos_scale, disp_scale, topo)
    v, ee, u, hv, he, hu = _step(node_attr, edge_attr, hv, he, hu, ce, cv, enc, core, core_fc, recurrent, True, topo)
    return v, ee, u, hv, he, hu, node_attr


@njit(cache=True, error_model="numpy")
def _reconstruct(past_xy, edge_classes, destinations, wind, dest, enc, core, core_fc, dec, recurrent,
                 future, pos_scale, disp_scale, topo):
    """``MTPTrajectory.forward``: ``past_xy (B, N, P, 2)`` m (float64) and a mode per scene -> ``(B, N, F, 2)``
    m."""
    n = topo[0]
    nb, _, p, _ = past_xy.shape
    ce = _embed(edge_classes, wind)
    cv = _embed(destinations, dest)
    v, ee, u, hv, he, hu, node_attr = _history(past_xy, ce, cv, enc, core, core_fc, recurrent, pos_scale,
                                               disp_scale, topo)
    disp = node_attr[:, 2:] + _decode(v, ee, u, ce, cv, dec, topo)  # the normalised per-step displacement
    pos = np.empty((nb * n, 2))
    for b in range(nb):
        for i in range(n):
            pos[b * n + i] = past_xy[b, i, p - 1]
    out = np.empty((nb, n, future, 2))
    for f in range(future):
        if f > 0:
            node_attr, edge_attr = _graph_of(pos, disp, pos_scale, topo)
            v, ee, u, hv, he, hu = _step(node_attr, edge_attr, hv, he, hu, ce, cv, enc, core, core_fc, recurrent,
                                         True, topo)
            disp = disp + _decode(v, ee, u, ce, cv, dec, topo)
        pos = pos + disp * disp_scale
        for b in range(nb):
            for i in range(n):
                out[b, i, f] = pos[b * n + i]
    return out


@njit(cache=True, error_model="numpy")
def _history_params(past_xy, enc, core, core_fc, gauss_e, gauss_v, recurrent, pos_scale, disp_scale, topo):
    """``MTPModePredictor.history_params``: the latent Gaussian at the last history step, as the outputs
    of the two Gaussian heads: edges ``(B * E, 2Z)`` and nodes ``(B * N, 2Z)`` (mu, then the log-variance)."""
    nb = past_xy.shape[0]
    no_ce = np.zeros((nb * topo[1].shape[0], 0), DTYPE)  # no mode input
    no_cv = np.zeros((nb * topo[0], 0), DTYPE)
    v, ee, _, _, _, _, _ = _history(past_xy, no_ce, no_cv, enc, core, core_fc, recurrent, pos_scale, disp_scale,
                                    topo)
    return _linear(ee, gauss_e), _linear(v, gauss_v)


# ------------------------------------------------------------------------- weights from torch ---

def _arr(t) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().numpy().astype(DTYPE))


def _lin(m: nn.Linear | None, weight=None, bias=None) -> tuple[np.ndarray, np.ndarray]:
    """A linear layer (or a GRU cell's ``weight``, ``bias`` pair) as (W^T, b); zeros for no bias."""
    w = _arr(m.weight if m is not None else weight)
    b = m.bias if m is not None else bias
    return np.ascontiguousarray(w.T), (_arr(b) if b is not None else np.zeros(w.shape[0], DTYPE))


def _ln(m: nn.LayerNorm) -> tuple[np.ndarray, np.ndarray]:
    if m.eps != LN_EPS or not m.elementwise_affine:
        raise ValueError("fast inference assumes affine LayerNorms with eps 1e-5")
    return _arr(m.weight), _arr(m.bias)


def _block_weights(b: GraphNetBlock) -> Block:
    ei = b.phi_e_in
    return Block(_lin(ei.edge), _lin(ei.node), _lin(ei.glob),
                 _ln(b.phi_e_out[0]), _lin(b.phi_e_out[2]),
                 _lin(b.phi_v[0]), _ln(b.phi_v[1]), _lin(b.phi_v[3]),
                 _lin(b.phi_u[0]), _ln(b.phi_u[1]), _lin(b.phi_u[3]))


def _core_weights(c: RecurrentGraphBlock) -> Core:
    if not c.residual:
        raise ValueError("fast inference assumes the residual G_re (g_l1 = g_l0 + Linear(g_h))")
    ei = c.gru_e_in
    return Core(_lin(ei.edge), _lin(ei.node), _lin(ei.glob), _lin(c.gru_e_hh),
                _lin(None, c.gru_v.weight_ih, c.gru_v.bias_ih),
                _lin(None, c.gru_v.weight_hh, c.gru_v.bias_hh),
                _lin(None, c.gru_u.weight_ih, c.gru_u.bias_ih),
                _lin(None, c.gru_u.weight_hh, c.gru_u.bias_hh),
                _lin(c.read_e), _lin(c.read_v), _lin(c.read_u))


def _encoder_weights(e: GraphEncoder) -> Encoder:
    return Encoder(_lin(e.embed_e), _lin(e.embed_v), _block_weights(e.block))


def _decoder_weights(d: GraphDecoder) -> Decoder:
    return Decoder(_lin(d.embed_e), _lin(d.embed_v), _lin(d.embed_u), _block_weights(d.block), _lin(d.head))


_NO_LIN = (np.zeros((0, 0), DTYPE), np.zeros(0, DTYPE))
_NO_LN = (np.zeros(0, DTYPE), np.zeros(0, DTYPE))
#: zero-size stand-ins for the core a kind does not have, so that MTP and MTP-fc share one kernel signature
_NO_CORE = Core(*([_NO_LIN] * 11))
_NO_BLOCK = Block(_NO_LIN, _NO_LIN, _NO_LIN, _NO_LN, _NO_LIN, _NO_LIN, _NO_LN, _NO_LIN, _NO_LIN, _NO_LN, _NO_LIN)


class FastMTP:
    """The compiled inference path of one MTP / MTP-fc checkpoint (weights copied at construction).

    Args:
        mode: the checkpoint's :class:`~mtp_sumo.model.mtp.MTPModePredictor`.
        trajectory: its :class:`~mtp_sumo.model.mtp.MTPTrajectory`.
    """

    def __init__(self, mode: nn.Module, trajectory: nn.Module):
        from mtp_sumo.topology import ordered_pairs

        cfg = trajectory.cfg
        if not cfg.residual_recurrent:
            raise ValueError("fast inference assumes the residual G_re (g_l1 = g_l0 + Linear(g_h))")
        pairs = ordered_pairs(cfg.n_agents)
        self.n_agents, self.future, self.latent = cfg.n_agents, cfg.future, cfg.latent
        self.n_edges = len(pairs)
        self.pos_scale, self.disp_scale = float(cfg.pos_scale), float(cfg.disp_scale)
        self.topo = Topology(cfg.n_agents, np.array([s for s, _ in pairs], np.int64),
                             np.array([r for _, r in pairs], np.int64))
        self.recurrent = bool(trajectory.recurrent)
        if bool(mode.recurrent) != self.recurrent:
            raise ValueError("mode predictor and trajectory model disagree on recurrence")
        step = trajectory.step
        self.wind = _arr(trajectory.cond.wind.weight)
        self.dest = _arr(trajectory.cond.dest.weight)
        self.t_enc = _encoder_weights(step.encoder)
        self.t_dec = _decoder_weights(step.decoder)
        self.m_enc = _encoder_weights(mode.encoder)
        self.m_gauss_e = _lin(mode.edge_gauss)
        self.m_gauss_v = _lin(mode.node_gauss)
        if self.recurrent:
            self.t_core, self.t_core_fc = _core_weights(step.core), _NO_BLOCK
            self.m_core, self.m_core_fc = _core_weights(mode.core), _NO_BLOCK
        else:
            self.t_core, self.t_core_fc = _NO_CORE, _block_weights(step.core)
            self.m_core, self.m_core_fc = _NO_CORE, _block_weights(mode.core)

    def history_params(self, past_xy: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """``past_xy (B, N, P, 2)`` m -> ``[(mu, logvar) edges (B, E, Z), (mu, logvar) nodes (B, N, Z)]``
        (float32, log-variances clamped to [-8, 8]), as ``MTPModePredictor.history_params``."""
        xy = np.ascontiguousarray(past_xy, dtype=np.float64)
        b, z = xy.shape[0], self.latent
        ge, gv = _history_params(xy, self.m_enc, self.m_core, self.m_core_fc, self.m_gauss_e, self.m_gauss_v,
                                 self.recurrent, self.pos_scale, self.disp_scale, self.topo)
        out = []
        for g, rows in ((ge, self.n_edges), (gv, self.n_agents)):
            mu = g[:, :z].reshape(b, rows, z).astype(np.float32)
            logvar = np.clip(g[:, z:], -8.0, 8.0).reshape(b, rows, z).astype(np.float32)
            out.append((mu, logvar))
        return out

    def reconstruct(self, past_xy: np.ndarray, edge_classes: np.ndarray, destinations: np.ndarray,
                    future: int | None = None) -> np.ndarray:
        """``past_xy (B, N, P, 2)`` m, mode ``(B, E)`` / ``(B, N)`` -> future positions ``(B, N, F, 2)`` m
        (float32), as ``MTPTrajectory.forward``."""
        xy = np.ascontiguousarray(past_xy, dtype=np.float64)
        out = _reconstruct(xy, np.ascontiguousarray(edge_classes, dtype=np.int64),
                           np.ascontiguousarray(destinations, dtype=np.int64), self.wind, self.dest,
                           self.t_enc, self.t_core, self.t_core_fc, self.t_dec, self.recurrent,
                           int(future or self.future), self.pos_scale, self.disp_scale, self.topo)
        return out.astype(np.float32)

    def warm_up(self) -> "FastMTP":
        """Run both passes once on a small input: compiles the kernels on a machine that has no cached
        machine code yet (about a minute and a half on a slow 2-core machine), else loads them. Returns self."""
        xy = np.cumsum(np.full((1, self.n_agents, 3, 2), 0.5), axis=2) + 10.0
        self.history_params(xy)
        self.reconstruct(xy, np.zeros((1, self.n_edges), np.int64), np.ones((1, self.n_agents), np.int64), future=2)
        return self

"""Dense, batched graphs of n agents and the GraphNet blocks of MTP (Battaglia et al. 2018).

For our tiny fixed graphs (2-4 nodes, complete and directed) dense tensors beat scatter:

* nodes ``(B, N, Dv)``, edges ``(B, E, De)`` with ``E = N(N-1)`` in
  :func:`mtp_sumo.topology.ordered_pairs` order (edge k = sender ``s_k`` -> receiver ``r_k``),
  globals ``(B, Du)``;
* gathering node attributes for the edges is ``index_select`` with fixed index buffers and
  the mean over a node's incoming edges is one matrix product with a fixed ``(N, E)`` matrix.

One GraphNet update (the paper's Eq. 3), with conditioning ``w_k`` (edge) and ``d_i`` (node):

    e_k' = e_k + phi_e(e_k, v_sk, v_rk, u, w_k)
    v_i' = v_i + phi_v(mean_{k: r_k = i} e_k', v_i, u, d_i)
    u'   = u   + phi_u(mean_k e_k', mean_i v_i', u)

with each phi a small MLP (Linear -> LayerNorm -> ReLU -> Linear) and residual updates.

Graph attributes of one time step (DESIGN.md section 4), built by :func:`graph_sequence`:
node ``(x, y, dx, dy)``, positions divided by ``pos_scale`` and per-step displacements by
``disp_scale``; edge ``(x_s - x_r, y_s - y_r) / pos_scale``; global a zero vector.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from mtp_sumo.topology import ordered_pairs

NODE_DIM = 4  #: x, y, dx, dy
EDGE_DIM = 2  #: relative position
N_DEST = 4  #: destination one-hot (arms)
N_WIND = 2  #: winding-sign one-hot


@dataclass
class Graph:
    """A batch of complete directed graphs with the same N.

    Attributes:
        nodes: ``(B, N, Dv)``. edges: ``(B, N(N-1), De)``. globals: ``(B, Du)``.
    """

    nodes: Tensor
    edges: Tensor
    globals: Tensor

    def __post_init__(self) -> None:
        b, n = self.nodes.shape[:2]
        if self.edges.dim() != 3 or self.edges.shape[0] != b or self.edges.shape[1] != n * (n - 1):
            raise ValueError(f"edges {tuple(self.edges.shape)} do not fit nodes {tuple(self.nodes.shape)}")
        if self.globals.dim() != 2 or self.globals.shape[0] != b:
            raise ValueError(f"globals {tuple(self.globals.shape)} do not fit batch {b}")


class CompleteGraph(nn.Module):
    """Index buffers of the complete directed graph on N nodes (no parameters)."""

    def __init__(self, n: int):
        super().__init__()
        pairs = ordered_pairs(n)
        self.n = n
        self.register_buffer("senders", torch.tensor([s for s, _ in pairs], dtype=torch.long), persistent=False)
        self.register_buffer("receivers", torch.tensor([r for _, r in pairs], dtype=torch.long), persistent=False)
        incoming = torch.zeros(n, len(pairs))
        for k, (_, r) in enumerate(pairs):
            incoming[r, k] = 1.0 / (n - 1)
        self.register_buffer("incoming_mean", incoming, persistent=False)
        # reverse edge of each edge: (i, j) -> (j, i)
        index = {p: k for k, p in enumerate(pairs)}
        self.register_buffer("reverse", torch.tensor([index[(r, s)] for s, r in pairs], dtype=torch.long),
                             persistent=False)

    @property
    def n_edges(self) -> int:
        return self.n * (self.n - 1)

    def gather(self, nodes: Tensor) -> tuple[Tensor, Tensor]:
        """``(B, N, D)`` -> sender and receiver attributes ``(B, E, D)`` each."""
        return nodes.index_select(1, self.senders), nodes.index_select(1, self.receivers)

    def aggregate(self, edges: Tensor) -> Tensor:
        """Mean over each node's incoming edges: ``(B, E, D)`` -> ``(B, N, D)``."""
        return torch.matmul(self.incoming_mean, edges)

    def relative(self, xy: Tensor) -> Tensor:
        """``(..., N, 2)`` positions -> ``(..., E, 2)`` sender minus receiver."""
        return xy.index_select(-2, self.senders) - xy.index_select(-2, self.receivers)


def mlp(d_in: int, hidden: int, d_out: int) -> nn.Sequential:
    """The update function phi: Linear -> LayerNorm -> ReLU -> Linear."""
    return nn.Sequential(nn.Linear(d_in, hidden), nn.LayerNorm(hidden), nn.ReLU(), nn.Linear(hidden, d_out))


class EdgeInput(nn.Module):
    """The first linear layer of an edge update over ``(e_k, v_sk, v_rk, u, w_k)``, computed without
    materialising the concatenation: the sender / receiver parts are projected once per node
    (N rows instead of N(N-1)) and gathered, the global part once per graph. The same function as
    ``Linear(cat(e, v_s, v_r, u, w))``."""

    def __init__(self, graph: CompleteGraph, de: int, dv: int, du: int, ce: int, d_out: int):
        super().__init__()
        self.graph = graph
        self.d_out = d_out
        self.edge = nn.Linear(de + ce, d_out)
        self.node = nn.Linear(dv, 2 * d_out, bias=False)
        self.glob = nn.Linear(du, d_out, bias=False)

    def forward(self, edges: Tensor, nodes: Tensor, globals_: Tensor, ce: Tensor | None) -> Tensor:
        x = self.edge(torch.cat([edges, ce], -1) if ce is not None else edges)
        pv = self.node(nodes)
        ps, pr = self.graph.gather(pv)
        return x + ps[..., :self.d_out] + pr[..., self.d_out:] + self.glob(globals_).unsqueeze(1)


class GraphNetBlock(nn.Module):
    """Edge, node and global updates with residuals (Eq. 3); attribute sizes are preserved.

    Args:
        graph: the index buffers. de, dv, du: edge, node, global sizes. ce, cv: sizes of the
        conditioning concatenated into every edge / node update (0 for none). hidden: MLP width.
    """

    def __init__(self, graph: CompleteGraph, de: int, dv: int, du: int, ce: int, cv: int, hidden: int):
        super().__init__()
        self.graph = graph
        # phi_e = Linear(e, v_s, v_r, u, w) -> LayerNorm -> ReLU -> Linear
        self.phi_e_in = EdgeInput(graph, de, dv, du, ce, hidden)
        self.phi_e_out = nn.Sequential(nn.LayerNorm(hidden), nn.ReLU(), nn.Linear(hidden, de))
        self.phi_v = mlp(de + dv + du + cv, hidden, dv)
        self.phi_u = mlp(de + dv + du, hidden, du)

    def forward(self, g: Graph, ce: Tensor | None = None, cv: Tensor | None = None) -> Graph:
        n = g.nodes.shape[1]
        edges = g.edges + self.phi_e_out(self.phi_e_in(g.edges, g.nodes, g.globals, ce))
        uv = g.globals.unsqueeze(1).expand(-1, n, -1)
        node_in = [self.graph.aggregate(edges), g.nodes, uv] + ([cv] if cv is not None else [])
        nodes = g.nodes + self.phi_v(torch.cat(node_in, -1))
        glob = g.globals + self.phi_u(torch.cat([edges.mean(1), nodes.mean(1), g.globals], -1))
        return Graph(nodes, edges, glob)


class GraphEncoder(nn.Module):
    """G_en: embed raw attributes linearly to ``hidden`` then one :class:`GraphNetBlock`."""

    def __init__(self, graph: CompleteGraph, de_in: int, dv_in: int, hidden: int, ce: int, cv: int):
        super().__init__()
        self.hidden = hidden
        self.embed_e = nn.Linear(de_in, hidden)
        self.embed_v = nn.Linear(dv_in, hidden)
        self.block = GraphNetBlock(graph, hidden, hidden, hidden, ce, cv, hidden)

    def forward(self, nodes: Tensor, edges: Tensor, ce: Tensor | None = None, cv: Tensor | None = None) -> Graph:
        glob = nodes.new_zeros(nodes.shape[0], self.hidden)  # the zero global attribute, embedded as zeros
        return self.block(Graph(self.embed_v(nodes), self.embed_e(edges), glob), ce, cv)


def gru_update(gates_in: Tensor, h: Tensor, hh: nn.Linear) -> Tensor:
    """A GRU cell (Cho et al. 2014) from precomputed input gates ``(..., 3H)`` (r, z, n order)."""
    gh = hh(h)
    ir, iz, i_n = gates_in.chunk(3, -1)
    hr, hz, h_n = gh.chunk(3, -1)
    r = torch.sigmoid(ir + hr)
    z = torch.sigmoid(iz + hz)
    cand = torch.tanh(i_n + r * h_n)
    return cand + z * (h - cand)


class RecurrentGraphBlock(nn.Module):
    """G_re: the GraphNet update with separate GRU cells as phi_e, phi_v, phi_u.

    The hidden graph ``g_h`` (size ``recurrent``) is the GRUs' state. The block "modifies g_l0 into
    g_l1" (paper): with ``residual`` (default) ``g_l1 = g_l0 + Linear(g_h')``, the residual pattern of
    every other update; else ``g_l1 = g_h'``. Inputs per element follow Eq. 3 (edge: e, v_s, v_r, u, w; node: mean incoming
    updated edges, v, u, d; global: mean edges, mean nodes, u). The edge GRU's input gates use
    :class:`EdgeInput` (no concatenation per edge).
    """

    def __init__(self, graph: CompleteGraph, hidden: int, recurrent: int, ce: int, cv: int, residual: bool = True):
        super().__init__()
        self.graph = graph
        self.recurrent = recurrent
        self.residual = residual
        if residual:  # g_l1 = g_l0 + Linear(new hidden), per edge / node / global
            self.read_e = nn.Linear(recurrent, hidden)
            self.read_v = nn.Linear(recurrent, hidden)
            self.read_u = nn.Linear(recurrent, hidden)
        self.gru_e_in = EdgeInput(graph, hidden, hidden, hidden, ce, 3 * recurrent)
        self.gru_e_hh = nn.Linear(recurrent, 3 * recurrent)
        self.gru_v = nn.GRUCell(recurrent + hidden + hidden + cv, recurrent)
        self.gru_u = nn.GRUCell(2 * recurrent + hidden, recurrent)

    def initial(self, b: int, like: Tensor) -> Graph:
        n, e = self.graph.n, self.graph.n_edges
        r = self.recurrent
        return Graph(like.new_zeros(b, n, r), like.new_zeros(b, e, r), like.new_zeros(b, r))

    def forward(self, g: Graph, h: Graph, ce: Tensor | None = None, cv: Tensor | None = None) -> Graph:
        b, n = g.nodes.shape[:2]
        he = gru_update(self.gru_e_in(g.edges, g.nodes, g.globals, ce), h.edges, self.gru_e_hh)
        node_in = [self.graph.aggregate(he), g.nodes, g.globals.unsqueeze(1).expand(-1, n, -1)]
        node_in += [cv] if cv is not None else []
        hv = self.gru_v(torch.cat(node_in, -1).reshape(b * n, -1), h.nodes.reshape(b * n, -1)).reshape(b, n, -1)
        hu = self.gru_u(torch.cat([he.mean(1), hv.mean(1), g.globals], -1), h.globals)
        return Graph(hv, he, hu)

    @property
    def out_size(self) -> int:
        """Size of the attributes of :meth:`modify`'s output graph."""
        return self.read_e.out_features if self.residual else self.recurrent

    def modify(self, g: Graph, h: Graph) -> Graph:
        """The output g_l1 from the input g_l0 and the new hidden graph: ``g_l0 + Linear(h)`` (residual,
        like every other update), or ``h`` itself with ``residual=False``."""
        if not self.residual:
            return h
        return Graph(g.nodes + self.read_v(h.nodes), g.edges + self.read_e(h.edges), g.globals + self.read_u(h.globals))


class GraphDecoder(nn.Module):
    """G_de: embed the latent graph to ``hidden``, one :class:`GraphNetBlock`, a node head of size ``d_out``
    (zero-initialised: it is a residual on the node attributes)."""

    def __init__(self, graph: CompleteGraph, d_in: int, hidden: int, ce: int, cv: int, d_out: int):
        super().__init__()
        self.embed_e = nn.Linear(d_in, hidden)
        self.embed_v = nn.Linear(d_in, hidden)
        self.embed_u = nn.Linear(d_in, hidden)
        self.block = GraphNetBlock(graph, hidden, hidden, hidden, ce, cv, hidden)
        self.head = nn.Linear(hidden, d_out)
        nn.init.zeros_(self.head.weight)  # the residual output starts at zero
        nn.init.zeros_(self.head.bias)

    def forward(self, g: Graph, ce: Tensor | None = None, cv: Tensor | None = None) -> tuple[Tensor, Graph]:
        out = self.block(Graph(self.embed_v(g.nodes), self.embed_e(g.edges), self.embed_u(g.globals)), ce, cv)
        return self.head(out.nodes), out


def node_features(xy: Tensor, pos_scale: float, disp_scale: float) -> Tensor:
    """Positions ``(B, N, T, 2)`` (m) -> node attributes ``(B, T, N, 4)``: x, y, dx, dy, normalised.

    ``dx_t = x_t - x_{t-1}``; the first step takes the second step's displacement (a window carries
    no step before its first), so that the same 15 positions give the same graphs everywhere.
    """
    if xy.shape[2] < 2:
        raise ValueError("at least two steps are needed for displacements")
    disp = xy[:, :, 1:] - xy[:, :, :-1]
    disp = torch.cat([disp[:, :, :1], disp], dim=2)
    feats = torch.cat([xy / pos_scale, disp / disp_scale], dim=-1)
    return feats.transpose(1, 2)


def graph_sequence(xy: Tensor, graph: CompleteGraph, pos_scale: float, disp_scale: float
                   ) -> tuple[Tensor, Tensor]:
    """Positions ``(B, N, T, 2)`` -> node attributes ``(B, T, N, 4)`` and edge attributes ``(B, T, E, 2)``."""
    nodes = node_features(xy, pos_scale, disp_scale)
    edges = graph.relative(xy.transpose(1, 2)) / pos_scale
    return nodes, edges

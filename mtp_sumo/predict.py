"""One predictor for the prediction benchmark and the MTPnav planner.

    history (n, 15, 4) [x_m, y_m, heading_rad, speed_mps] + origin arms
      -> mode predictor: 100 latent samples -> argmax per edge and per node -> mode tuples
      -> drop tuples where an agent's destination is its origin, w_ij != w_ji, or (optionally)
         the ego's destination differs from the known one; keep the distinct ones,
         probability = count / surviving samples
      -> the trajectory model reconstructs every distinct mode, all in one batch
      -> Prediction: modes, probabilities (sum 1), joint trajectories (M, n, 25, 2)

Positions are metres in the intersection frame (x east, y north, centre at the origin); arms
0 south, 1 east, 2 north, 3 west. The models were trained with agent 0 (the ego) on arm 0; a scene
whose agent 0 comes from another arm is turned by quarter turns so that it does, and the answer
turned back (``canonical=True``, for the symmetric bundled cross). If no sample survives the filters, the single mode built from
the latent means under the same constraints is returned with probability 1.

For the MFP checkpoint the K joint futures are returned (``modes`` is None, probabilities the
renormalised product of the agents' priors); for constant velocity (``Predictor.constant_velocity``)
one future with probability 1.

``Predictor.bundled(n)`` loads the MTP model shipped in ``mtp_sumo/models/`` for n agents.
"""

from __future__ import annotations

import copy
import functools
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from numba import njit
from torch import Tensor

from mtp_sumo.model.baselines import ConstantVelocity
from mtp_sumo.model.checkpoint import Checkpoint, CheckpointError, bundled_mtp, load_checkpoint
from mtp_sumo.model.graph import N_DEST, CompleteGraph
from mtp_sumo.model.mtp import ModelConfig
from mtp_sumo.topology import Mode, ordered_pairs, unordered_pairs

log = logging.getLogger(__name__)

MODE_KINDS = ("mtp", "mtp-fc", "gru")
FAST_KINDS = ("mtp", "mtp-fc")  #: kinds with a compiled inference path (mtp_sumo.model.fast)
#: counterclockwise rotations by 0, 1, 2, 3 quarter turns (exact); arm a + k = arm a turned by k
QUARTER_TURNS = np.array([[[1, 0], [0, 1]], [[0, -1], [1, 0]], [[-1, 0], [0, -1]], [[0, 1], [-1, 0]]],
                         dtype=np.float32)


@dataclass
class Prediction:
    """Distinct predicted futures of one scene (most probable first from :class:`Predictor`): what a
    predictor returns to MTPnav (:class:`mtp_sumo.plan.PredictorProtocol`).

    The ego is predicted too: row ``trajectories[m, 0]`` is the ego's future in mode m, and MTPnav takes
    each of these rows as one of the ego's candidate plans (retimed to at most its target speed and
    projected onto its path); rows ``1:`` are the other agents', against which the candidates are scored.
    A predictor that left the ego out would give MTPnav nothing to choose from.

    Attributes:
        modes: one :class:`~mtp_sumo.topology.Mode` per row (destinations and winding signs), or None
            where the predictor has no modes (MFP, constant velocity, a user's). MTPnav uses them to name
            rows in its log, to weigh the other agents' paths by destination and, on a T junction, to drop
            modes toward the missing arm; with None every row counts and every path weighs 1.
        probabilities: ``(M,)`` each row's probability; they sum to 1.
        trajectories: ``(M, n, F, 2)`` future positions of the footprint centres (m), agent 0 the ego,
            the agents in the order of the history asked about; entry f is f + 1 steps ahead, at the
            scenario's step (0.1 s, F = 25 for the bundled models). In the frame of that history: MTPnav
            asks in the intersection frame (the junction centre at the origin, arm 0 along -y) and turns
            the answer back into network coordinates.
        samples_kept: how many of the predictor's latent samples (``samples``, 100 by default) passed
            the filters (no destination equal to its origin, ``w_ij == w_ji``, the ego's known
            destination); each distinct mode's probability is its count among them divided by
            ``samples_kept``. 0 where none passed and the single mode of the latent means was returned
            (probability 1), and for predictors that do not sample (MFP, constant velocity, a user's:
            pass 0). MTPnav does not read it; it shows how much of the model's distribution the
            constraints allowed.
    """

    modes: list[Mode] | None
    probabilities: np.ndarray
    trajectories: np.ndarray
    samples_kept: int

    def __len__(self) -> int:
        return len(self.probabilities)


@dataclass
class BatchPrediction:
    """Predictions of B scenes, flat over their modes (M_total rows), grouped by scene.

    Attributes:
        window: ``(M,)`` scene index of each row. probabilities ``(M,)``. trajectories ``(M, n, F, 2)``.
        edge_classes ``(M, E)`` / destinations ``(M, n)``: the mode of each row (-1 for MFP / CV).
        samples_kept: ``(B,)``.
    """

    window: np.ndarray
    probabilities: np.ndarray
    trajectories: np.ndarray
    edge_classes: np.ndarray
    destinations: np.ndarray
    samples_kept: np.ndarray

    def scene(self, b: int, origins: np.ndarray | None = None) -> Prediction:
        rows = np.flatnonzero(self.window == b)
        modes = None
        if origins is not None and len(rows) and self.destinations[rows[0], 0] >= 0:
            o = tuple(int(a) for a in origins)
            signs = np.where(self.edge_classes[rows][:, _pair_edges(len(o))] == 1, 1, -1).tolist()
            modes = [Mode(o, tuple(d), tuple(w)) for d, w in zip(self.destinations[rows].tolist(), signs)]
        return Prediction(modes, self.probabilities[rows], self.trajectories[rows], int(self.samples_kept[b]))


@functools.lru_cache(maxsize=None)
def _pair_edges(n: int) -> np.ndarray:
    """The ordered edge (i, j) of each unordered pair i < j."""
    index = {p: k for k, p in enumerate(ordered_pairs(n))}
    return np.array([index[p] for p in unordered_pairs(n)], dtype=np.int64)


def distinct_classes(edge_classes: np.ndarray, destinations: np.ndarray, origins: np.ndarray,
                     ego_destination: np.ndarray, reverse: np.ndarray, ego_index: int = 0
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Distinct, filtered modes of S sampled modes per scene, batched over scenes, in one compiled loop (at a
    few hundred samples numpy's per-call costs were most of the time; the tests hold a numpy reference).

    Args:
        edge_classes ``(B, S, E)`` winding classes, destinations ``(B, S, N)`` arms (the argmax of each
        sample's logits); origins ``(B, N)``; ego_destination ``(B,)`` arm or -1 (unknown: no ego
        filter); reverse ``(E,)`` the edge (j, i) of each edge (i, j).
    Returns:
        window ``(M,)``, edge classes ``(M, E)``, destinations ``(M, N)``, probabilities ``(M,)`` (per
        scene they sum to 1 over the surviving samples), kept samples per scene ``(B,)``. Scenes
        with no surviving sample have no rows. Rows are grouped by scene, most probable first (ties:
        in the order of their codes).
    """
    ec = np.ascontiguousarray(edge_classes, dtype=np.int64)
    dn = np.ascontiguousarray(destinations, dtype=np.int64)
    return _distinct_classes(ec, dn, np.ascontiguousarray(origins, dtype=np.int64),
                             np.ascontiguousarray(ego_destination, dtype=np.int64),
                             np.ascontiguousarray(reverse, dtype=np.int64), int(ego_index))


@njit(cache=True)
def _distinct_classes(ec, dn, origins, ego, reverse, ego_index):
    nb, ns, e = ec.shape
    n = dn.shape[2]
    node_weight = 2 ** e
    base = 2 ** (e + 2 * n)
    kept = np.zeros(nb, np.int64)
    keys = np.empty(nb * ns, np.int64)
    m = 0
    for b in range(nb):
        for s in range(ns):
            ok = True
            for k in range(e):
                if ec[b, s, k] != ec[b, s, reverse[k]]:
                    ok = False
                    break
            for a in range(n):
                if ok and dn[b, s, a] == origins[b, a]:
                    ok = False
            if ok and ego[b] >= 0 and dn[b, s, ego_index] != ego[b]:
                ok = False
            if not ok:
                continue
            code = 0
            for k in range(e):
                code += ec[b, s, k] * 2 ** k
            for a in range(n):
                code += dn[b, s, a] * 4 ** a * node_weight
            keys[m] = b * base + code
            m += 1
            kept[b] += 1
    keys = np.sort(keys[:m])
    uniq = np.empty(m, np.int64)
    counts = np.empty(m, np.int64)
    u = 0
    for t in range(m):
        if u > 0 and keys[t] == uniq[u - 1]:
            counts[u - 1] += 1
        else:
            uniq[u] = keys[t]
            counts[u] = 1
            u += 1
    window = uniq[:u] // base
    code = uniq[:u] % base
    prob = np.empty(u)
    for t in range(u):
        prob[t] = np.float64(counts[t]) / np.float64(kept[window[t]])
    # per scene (the keys are sorted by scene, then code), most probable first; ties keep the code order
    order = np.arange(u)
    start = 0
    while start < u:
        end = start
        while end < u and window[end] == window[start]:
            end += 1
        for t in range(start + 1, end):  # a stable insertion sort by descending probability
            cur = order[t]
            q = t - 1
            while q >= start and prob[order[q]] < prob[cur]:
                order[q + 1] = order[q]
                q -= 1
            order[q + 1] = cur
        start = end
    w_out = np.empty(u, np.int64)
    p_out = np.empty(u)
    ec_out = np.empty((u, e), np.int64)
    dn_out = np.empty((u, n), np.int64)
    for t in range(u):
        c = code[order[t]]
        w_out[t] = window[order[t]]
        p_out[t] = prob[order[t]]
        for k in range(e):
            ec_out[t, k] = (c // 2 ** k) % 2
        for a in range(n):
            dn_out[t, a] = (c // (4 ** a * node_weight)) % 4
    return w_out, ec_out, dn_out, p_out, kept


def distinct_modes(edge_logits: Tensor, node_logits: Tensor, origins: Tensor, ego_destination: Tensor,
                   graph: CompleteGraph, ego_index: int = 0) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """:func:`distinct_classes` of the argmax of S latent samples' logits per scene: ``edge_logits
    (B, S, E, 2)``, ``node_logits (B, S, N, 4)``, origins ``(B, N)``, ego_destination ``(B,)``; the same
    outputs, as tensors."""
    out = distinct_classes(edge_logits.argmax(-1).numpy(), node_logits.argmax(-1).numpy(), origins.numpy(),
                           ego_destination.numpy(), graph.reverse.numpy(), ego_index)
    return tuple(torch.from_numpy(np.ascontiguousarray(x)) for x in out)


def fallback_modes(edge_logits: Tensor, node_logits: Tensor, origins: Tensor, ego_destination: Tensor,
                   graph: CompleteGraph, ego_index: int = 0) -> tuple[Tensor, Tensor]:
    """The most likely mode under the constraints from one set of logits (``(B, E, 2)``, ``(B, N, 4)``):
    each pair's sign from the summed logits of (i, j) and (j, i); destinations never the origin and
    the ego's the known one. Returns edge classes ``(B, E)`` and destinations ``(B, N)``."""
    sym = edge_logits + edge_logits.index_select(1, graph.reverse)
    ec = sym.argmax(-1)
    mask = torch.nn.functional.one_hot(origins, N_DEST).bool()
    logits = node_logits.masked_fill(mask, float("-inf"))
    known = (ego_destination >= 0).unsqueeze(1)
    allowed = torch.nn.functional.one_hot(ego_destination.clamp_min(0), N_DEST).bool()
    ego_logits = logits[:, ego_index].masked_fill(known & ~allowed, float("-inf"))
    logits = torch.cat([logits[:, :ego_index], ego_logits.unsqueeze(1), logits[:, ego_index + 1:]], 1)
    return ec, logits.argmax(-1)


class Predictor:
    """Distinct modes with probabilities and joint trajectories from a checkpoint.

    Args:
        checkpoint: a path or a loaded :class:`~mtp_sumo.model.checkpoint.Checkpoint`.
        samples: latent samples per scene (100, as in the paper).
        seed: seed of the latent samples (a generator owned by the predictor).
        fast: run MTP and MTP-fc through their compiled inference path (:mod:`mtp_sumo.model.fast`:
            the same functions as numba kernels, about 3x less time per call than TorchScript; compiled
            once per machine and cached on disk, weights copied once per loaded checkpoint). Built, it is
            checked against the torch modules once per loaded checkpoint: every module of a type and setting
            the kernels implement, and one deterministic call through both within 1e-5 m with the same
            sampled classes. If it cannot be built or differs, a warning is logged once per checkpoint and
            eager PyTorch is used from then on (:attr:`backend` says which runs).
        chunk: largest batch of reconstructions run at once.
        latent_temperature: the latent samples are drawn with their standard deviation times this
            (1: the model's own distribution, as in the paper's protocol; above 1 finds more of the
            less likely modes and flattens the probabilities).
        device: where the PyTorch modules run (a ``torch.device`` or its name): the checkpoint's modules
            are moved there, and inputs and outputs cross to it and back. The compiled path runs on the
            CPU, so where it is wanted (``fast`` with MTP or MTP-fc) the modules stay on the CPU. The
            latent samples are drawn on the CPU either way, so every device draws the same ones.
    """

    def __init__(self, checkpoint: Path | str | Checkpoint, samples: int = 100, seed: int = 0, fast: bool = True,
                 chunk: int = 4096, latent_temperature: float = 1.0, device: torch.device | str = "cpu"):
        if not latent_temperature > 0.0:
            raise ValueError(f"latent_temperature must be positive, got {latent_temperature}")
        self.latent_temperature = float(latent_temperature)
        self.ckpt = checkpoint if isinstance(checkpoint, Checkpoint) else load_checkpoint(checkpoint)
        self.config: ModelConfig = self.ckpt.config
        if self.config.kind not in MODE_KINDS + ("mfp", "cv"):
            raise CheckpointError(f"cannot predict with a {self.config.kind!r} model")
        self.samples = samples
        self.chunk = chunk
        self.generator = torch.Generator().manual_seed(seed)
        self.graph = CompleteGraph(self.config.n_agents)
        self._reverse = self.graph.reverse.numpy()
        self._want_fast = fast and self.config.kind in FAST_KINDS
        self.device = torch.device("cpu") if self._want_fast else torch.device(device)
        for module in self.ckpt.modules.values():
            module.to(self.device)
        self._cv = ConstantVelocity(self.config.future)

    @classmethod
    def bundled(cls, n_agents: int, **kwargs) -> "Predictor":
        """The MTP model shipped with the package for ``n_agents`` agents."""
        return cls(bundled_mtp(n_agents), **kwargs)

    @classmethod
    def constant_velocity(cls, n_agents: int, past: int = 15, future: int = 25) -> "Predictor":
        cfg = ModelConfig(kind="cv", n_agents=n_agents, past=past, future=future)
        return cls(Checkpoint(cfg, {}, {}), fast=False)

    def seeded(self, seed: int, latent_temperature: float | None = None) -> "Predictor":
        """A predictor on this one's model (its weights and compiled path are shared, nothing is copied) with
        its own latent generator seeded with ``seed`` and, if given, its own latent temperature: what one trial's
        planner holds, so that trials run side by side (:func:`mtp_sumo.rollout.run_trials_side_by_side`) draw
        what each would draw alone."""
        clone = copy.copy(self)
        clone.generator = torch.Generator().manual_seed(int(seed))
        if latent_temperature is not None:
            if not latent_temperature > 0.0:
                raise ValueError(f"latent_temperature must be positive, got {latent_temperature}")
            clone.latent_temperature = float(latent_temperature)
        return clone

    @property
    def n_agents(self) -> int:
        return self.config.n_agents

    @property
    def kind(self) -> str:
        return self.config.kind

    @property
    def name(self) -> str:
        return self.ckpt.display_name

    def _check(self, past_xy: np.ndarray) -> None:
        cfg = self.config
        if past_xy.ndim != 4 or past_xy.shape[1] != cfg.n_agents or past_xy.shape[3] != 2:
            raise ValueError(f"history must be (B, {cfg.n_agents}, T, 2+) for this {cfg.n_agents}-agent model, "
                             f"got {tuple(past_xy.shape)}")
        if past_xy.shape[2] < 2:
            raise ValueError("history needs at least 2 steps")

    def predict(self, history: np.ndarray, origins, ego_destination: int | None = None,
                ego_index: int = 0, canonical: bool = True) -> Prediction:
        """One scene: ``history (n, P, 4)`` [x, y, heading, speed] (the last 15 steps are used), origin arms
        ``(n,)``, the ego's destination arm if known. See :meth:`predict_batch` for ``canonical``."""
        history = np.asarray(history, dtype=np.float32)
        if history.ndim != 3 or history.shape[0] != self.n_agents or history.shape[2] < 2:
            raise ValueError(f"history must be ({self.n_agents}, 15, 4), got {history.shape}")
        origins = np.asarray(origins, dtype=np.int64).reshape(1, -1)
        ego = np.array([-1 if ego_destination is None else int(ego_destination)])
        heading = history[None, :, :, 2] if history.shape[2] > 2 else None
        out = self.predict_batch(history[None, :, :, :2], origins, ego, heading=heading, ego_index=ego_index,
                                 canonical=canonical)
        return out.scene(0, origins[0])

    def predict_batch(self, past_xy: np.ndarray, origins: np.ndarray, ego_destinations: np.ndarray | None = None,
                      heading: np.ndarray | None = None, ego_index: int = 0, canonical: bool = True
                      ) -> BatchPrediction:
        """B scenes at once. ``past_xy (B, n, P, 2)`` m; ``origins (B, n)``; ``ego_destinations (B,)`` arm or
        -1 (None: all unknown); ``heading (B, n, P)`` rad (MFP only; else unused).

        ``canonical``: the models were trained with agent 0 on arm 0 (south); a scene whose agent 0 comes
        from another arm is turned by quarter turns about the centre so that it does (arms relabelled,
        windings unchanged: a rotation keeps orientation), predicted, and turned back. This assumes the
        four arms are alike under quarter turns, as on the bundled cross.
        """
        past_xy = np.asarray(past_xy, dtype=np.float32)
        self._check(past_xy)
        b, n = past_xy.shape[:2]
        origins = np.asarray(origins, dtype=np.int64).reshape(b, n)
        ego = (np.full(b, -1, dtype=np.int64) if ego_destinations is None
               else np.asarray(ego_destinations, dtype=np.int64).reshape(b))
        turns = origins[:, 0] % 4 if canonical else np.zeros(b, dtype=np.int64)
        if not turns.any():
            return self._predict(past_xy, origins, ego, heading, ego_index)
        past_xy = np.einsum("bij,bntj->bnti", QUARTER_TURNS[-turns % 4], past_xy).astype(np.float32)
        if heading is not None:
            heading = np.asarray(heading, dtype=np.float32) - (turns * (np.pi / 2)).astype(np.float32)[:, None, None]
        out = self._predict(past_xy, (origins - turns[:, None]) % 4, np.where(ego >= 0, (ego - turns) % 4, -1),
                            heading, ego_index)
        back = turns[out.window]
        out.trajectories = np.einsum("mij,mntj->mnti", QUARTER_TURNS[back], out.trajectories).astype(np.float32)
        out.destinations = np.where(out.destinations >= 0, (out.destinations + back[:, None]) % 4, out.destinations)
        return out

    @torch.inference_mode()
    def _predict(self, past_xy: np.ndarray, origins: np.ndarray, ego: np.ndarray, heading: np.ndarray | None,
                 ego_index: int) -> BatchPrediction:
        b = past_xy.shape[0]
        xy = torch.from_numpy(np.ascontiguousarray(past_xy[:, :, -self.config.past:]))  # on the CPU
        dev = self.device
        kind = self.kind
        if kind == "cv":
            traj = self._cv(xy)[:, 0].numpy()
            return BatchPrediction(np.arange(b), np.ones(b), traj, -np.ones((b, self.graph.n_edges), np.int64),
                                   -np.ones((b, self.n_agents), np.int64), np.zeros(b, np.int64))
        if kind == "mfp":
            if heading is None:
                raise ValueError("the MFP model needs headings")
            head = torch.from_numpy(np.ascontiguousarray(np.asarray(heading, np.float32)[:, :, -self.config.past:]))
            mean, prob = (t.cpu() for t in self.ckpt.modules["mfp"].predict(xy.to(dev), head.to(dev)))
            k = mean.shape[1]
            return BatchPrediction(np.repeat(np.arange(b), k), prob.reshape(-1).numpy().astype(np.float64),
                                   mean.reshape(b * k, *mean.shape[2:]).numpy(),
                                   -np.ones((b * k, self.graph.n_edges), np.int64),
                                   -np.ones((b * k, self.n_agents), np.int64), np.zeros(b, np.int64))
        mode = self.ckpt.modules["mode"]
        fast = self._fast()
        if fast is not None:
            params = fast.history_params(xy.numpy())
        else:
            params = [(mu.cpu().numpy(), lv.cpu().numpy()) for mu, lv in mode.history_params(xy.to(dev))]
        # the latent samples: the predictor's generator, in the same order on either path
        eps = [torch.randn((b, self.samples) + mu.shape[1:], generator=self.generator).numpy() for mu, _ in params]
        scales = [np.float32(self.latent_temperature) * np.exp(np.float32(0.5) * lv) for _, lv in params]
        if fast is not None:
            ec_s, dn_s = fast.sample_classes(params, eps, scales)
        else:
            zs = [torch.from_numpy(mu[:, None] + e * sc[:, None]).to(dev)
                  for (mu, _), e, sc in zip(params, eps, scales)]
            edge_logits, node_logits = mode.decode(zs)
            ec_s, dn_s = edge_logits.argmax(-1).cpu().numpy(), node_logits.argmax(-1).cpu().numpy()
        window, ec, dn, prob, kept = distinct_classes(ec_s, dn_s, origins, ego, self._reverse, ego_index)
        empty = np.flatnonzero(kept == 0)
        if len(empty):  # no sample survived the filters: the constrained mode of the latent means
            e_mean, n_mean = (t.cpu() for t in mode.decode([torch.from_numpy(mu[empty]).to(dev) for mu, _ in params]))
            f_ec, f_dn = fallback_modes(e_mean, n_mean, torch.from_numpy(origins[empty]),
                                        torch.from_numpy(ego[empty]), self.graph, ego_index)
            window = np.concatenate([window, empty])
            ec, dn = np.concatenate([ec, f_ec.numpy()]), np.concatenate([dn, f_dn.numpy()])
            prob = np.concatenate([prob, np.ones(len(empty))])
            order = np.lexsort((-prob, window))
            window, ec, dn, prob = window[order], ec[order], dn[order], prob[order]
        traj = self.reconstruct(xy, torch.from_numpy(ec), torch.from_numpy(dn), scene=window)
        return BatchPrediction(window, prob, traj.numpy(), ec, dn, kept)

    @property
    def backend(self) -> str:
        """What runs the model: ``"numba"`` (the compiled path) or ``"torch"`` (eager PyTorch). For MTP and
        MTP-fc this builds the compiled path if it is not built yet."""
        return "numba" if self._fast() is not None else "torch"

    def warm_up(self) -> "Predictor":
        """Build (and on a new machine compile) the fast path now rather than in the first prediction
        call, so that a planner's first call is as fast as the others. Returns self."""
        self._fast()
        return self

    def _fast(self):
        """The checkpoint's compiled inference path (:class:`~mtp_sumo.model.fast.FastMTP`), built on first
        use and kept on the checkpoint, so that predictors sharing a checkpoint share it; None for eager
        PyTorch. When built it checks itself against the torch modules: their types
        (:func:`~mtp_sumo.model.fast.layout_problem`), then one deterministic call through both
        (:meth:`~mtp_sumo.model.fast.FastMTP.compare_with_torch`, kept as ``ckpt.inference["fast_agreement"]``).
        A failure to build it or a difference is logged once and remembered (``ckpt.inference["fast_error"]``):
        it is not retried."""
        if not self._want_fast:
            return None
        cache = self.ckpt.inference
        if "fast" not in cache:
            cache["fast"] = None
            mode, trajectory = self.ckpt.modules["mode"], self.ckpt.modules["trajectory"]
            try:
                from mtp_sumo.model.fast import AGREEMENT_M, FastMTP

                built = FastMTP(mode, trajectory)  # LayoutError: a module the kernels do not implement
                agreement = built.compare_with_torch(mode, trajectory)  # compiles the kernels if need be
            except Exception as exc:  # noqa: BLE001 - any failure means eager PyTorch, said once
                cache["fast_error"] = f"{type(exc).__name__}: {exc}"
                log.warning("mtp_sumo: compiled inference unavailable for %s (%s); using eager PyTorch",
                            self.ckpt.path or self.name, cache["fast_error"])
                return None
            cache["fast_agreement"] = agreement
            if agreement.ok:
                cache["fast"] = built
            else:
                cache["fast_error"] = f"it differs from the torch model: {agreement}"
                log.warning("mtp_sumo: the compiled inference of %s differs from its torch model (%s; allowed: "
                            "%g m, the same classes); using eager PyTorch", self.ckpt.path or self.name, agreement,
                            AGREEMENT_M)
        return cache["fast"]

    @torch.inference_mode()
    def reconstruct(self, past_xy: Tensor, edge_classes: Tensor, destinations: Tensor,
                    scene: np.ndarray | None = None) -> Tensor:
        """The trajectory model on given modes: ``(M, n, P, 2)``, ``(M, E)``, ``(M, n)`` -> ``(M, n, F, 2)``.
        With ``scene (M,)``, ``past_xy (S, n, P, 2)`` holds the distinct scenes and mode m is of scene
        ``scene[m]`` (the compiled path then shares the work on a history between its modes)."""
        if edge_classes.shape[0] == 0:
            return past_xy.new_zeros((0, self.n_agents, self.config.future, 2))
        fast = self._fast()
        if fast is not None:
            return torch.from_numpy(fast.reconstruct(past_xy.numpy(), edge_classes.numpy(), destinations.numpy(),
                                                     scene=scene))
        if scene is not None:
            past_xy = past_xy[torch.from_numpy(np.asarray(scene, dtype=np.int64))]
        model, dev = self.ckpt.modules["trajectory"], self.device
        outs = [model(past_xy[i:i + self.chunk].to(dev), edge_classes[i:i + self.chunk].to(dev),
                      destinations[i:i + self.chunk].to(dev)).cpu()
                for i in range(0, past_xy.shape[0], self.chunk)]
        return torch.cat(outs)

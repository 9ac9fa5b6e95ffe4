"""Windows of 15 past + 25 future steps from a dataset store, split 9:1 by episode.

Data flow: ``DIR/manifest.json`` + ``DIR/shards/shard-*.parquet`` (one row per agent per
step, see :mod:`mtp_sumo.data.store`) -> :class:`Episodes` (every episode's positions and
headings, flat over steps, plus its whole-episode mode) -> :class:`Windows` (an index of
window starts, stride 3) -> batches ``(B, n, 40, 2)`` of positions in the intersection frame
(x east, y north, metres, centre at the origin) with the mode labels of their episodes.

The graph of one time step (node attributes x, y, dx, dy; all ordered pairs as edges with
relative positions; zero global) is built from these positions by
:func:`mtp_sumo.model.graph.graph_sequence`, so that training, evaluation and the
:class:`~mtp_sumo.predict.Predictor` share one construction.

Mode labels: the winding signs of the store are per unordered pair ``i < j``
(:func:`mtp_sumo.topology.unordered_pairs`); every ordered edge ``(i, j)`` takes the class
of its unordered pair (``w_ij = w_ji``), class 1 for +1 (clockwise) and 0 for -1, as
:meth:`mtp_sumo.topology.Mode.edge_classes`. Destinations are arm indices 0..3.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np

from mtp_sumo.atomic import atomic_path
from mtp_sumo.errors import UserError
from mtp_sumo.topology import (Mode, mode_from_key, mode_to_key, ordered_pairs, pairwise_winding_numbers,
                               unordered_pairs, winding_sign)

PAST_STEPS = 15  #: h_p
FUTURE_STEPS = 25  #: h_f
STRIDE = 3  #: steps between window starts
STEP_S = 0.1  #: 10 Hz
N_ARMS = 4

#: the columns this module reads from the store
COLUMNS = ["episode_id", "agent", "step", "x_m", "y_m", "heading_rad", "origin", "destination", "mode_key"]


class DataError(UserError, ValueError):
    """A dataset that cannot be windowed (missing, empty, inconsistent); the message names it."""


@dataclass(frozen=True)
class WindowConfig:
    """How windows are cut and split. Stored in every checkpoint so evaluation can check it.

    Attributes:
        past: history steps h_p. future: predicted steps h_f. stride: steps between starts.
        test_fraction: share of episodes held out for testing (0.1 = the paper's 9:1).
        val_fraction: share of the *training* episodes held out for validation during training.
        split_seed: seed of the episode permutation behind both splits.
    """

    past: int = PAST_STEPS
    future: int = FUTURE_STEPS
    stride: int = STRIDE
    test_fraction: float = 0.1
    val_fraction: float = 0.05
    split_seed: int = 0

    @property
    def length(self) -> int:
        return self.past + self.future

    def to_dict(self) -> dict:
        return asdict(self)


def edge_class_map(n: int) -> np.ndarray:
    """Index into the unordered pairs for every ordered edge: ``(n(n-1),)`` ints."""
    idx = {p: k for k, p in enumerate(unordered_pairs(n))}
    return np.array([idx[(min(i, j), max(i, j))] for i, j in ordered_pairs(n)], dtype=np.int64)


def edge_classes_from_signs(signs: np.ndarray) -> np.ndarray:
    """Unordered-pair winding signs ``(..., n(n-1)/2)`` of +1/-1 -> ordered-edge classes ``(..., n(n-1))``."""
    signs = np.asarray(signs)
    p = signs.shape[-1]
    n = int(round((1 + np.sqrt(1 + 8 * p)) / 2))
    return (signs[..., edge_class_map(n)] > 0).astype(np.int64)


@dataclass
class Episodes:
    """All episodes of one store, positions flat over steps.

    Attributes:
        n_agents: agents per episode (one value per store).
        episode_ids: ``(E,)`` int64.
        offsets: ``(E + 1,)`` int64; episode ``e``'s steps are ``xyh[offsets[e]:offsets[e + 1]]``.
        xyh: ``(S, n, 3)`` float32: x_m, y_m (intersection frame), heading_rad (counterclockwise from east).
        origins, destinations: ``(E, n)`` int64 arm indices.
        edge_classes: ``(E, n(n-1))`` int64 winding class per ordered edge of the whole-episode mode.
        mode_keys: ``(E,)`` str.
        run_starts: ``(E,)`` int64, the episode step of each run's first sample, or None (every run starts
            at step 0 of its own count: a grid store's). Flow scenes (:func:`flow_episodes`) are one run each.
        split_ids: the episode ids the 9:1 split is drawn over (:func:`split_episodes`), or None: those of
            ``episode_ids``. A flow store's are all its episodes, so that its split is the same whatever
            agent count its scenes have and whichever episodes hold one.
    """

    n_agents: int
    episode_ids: np.ndarray
    offsets: np.ndarray
    xyh: np.ndarray
    origins: np.ndarray
    destinations: np.ndarray
    edge_classes: np.ndarray
    mode_keys: np.ndarray
    run_starts: np.ndarray | None = None
    split_ids: np.ndarray | None = None

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    def __len__(self) -> int:
        return len(self.episode_ids)


def _from_frame(columns: dict[str, np.ndarray], source: str) -> Episodes:
    """Episodes from columns of the store's rows (any row order)."""
    ep = np.asarray(columns["episode_id"], dtype=np.int64)
    if len(ep) == 0:
        raise DataError(f"{source}: no rows")
    agent = np.asarray(columns["agent"], dtype=np.int64)
    step = np.asarray(columns["step"], dtype=np.int64)
    n = int(agent.max()) + 1
    order = np.lexsort((agent, step, ep))
    ep, agent, step = ep[order], agent[order], step[order]
    # one group per (episode, step); keep only steps where all n agents have a row
    new_group = np.ones(len(ep), dtype=bool)
    new_group[1:] = (ep[1:] != ep[:-1]) | (step[1:] != step[:-1])
    group_start = np.flatnonzero(new_group)
    group_size = np.diff(np.append(group_start, len(ep)))
    full = group_size == n
    if not full.all():
        # a partial step (an agent missing) cannot be a graph: drop it; windows then skip it
        keep_rows = np.repeat(full, group_size)
        order, ep, agent, step = order[keep_rows], ep[keep_rows], agent[keep_rows], step[keep_rows]
        group_start = np.arange(0, len(ep), n)
    if np.any(agent.reshape(-1, n) != np.arange(n)):
        raise DataError(f"{source}: duplicate agent rows within a step")
    xyh = np.stack([np.asarray(columns[c], dtype=np.float32)[order] for c in ("x_m", "y_m", "heading_rad")], -1)
    xyh = xyh.reshape(-1, n, 3)
    step_ep = ep[group_start]
    step_no = step[group_start]
    # a gap in the steps of one episode splits it into separate runs; windows never cross a run
    brk = np.ones(len(step_ep), dtype=bool)
    brk[1:] = (step_ep[1:] != step_ep[:-1]) | (step_no[1:] != step_no[:-1] + 1)
    run_start = np.flatnonzero(brk)
    offsets = np.append(run_start, len(step_ep)).astype(np.int64)
    run_ep = step_ep[run_start]
    # per-episode attributes from each agent's first row
    first_rows = order[group_start[run_start][:, None] + np.arange(n)[None, :]]
    origins = np.asarray(columns["origin"], dtype=np.int64)[first_rows]
    destinations = np.asarray(columns["destination"], dtype=np.int64)[first_rows]
    key_col = columns["mode_key"]
    if hasattr(key_col, "take"):  # a pyarrow array: convert only the rows needed
        keys = np.asarray(key_col.take(first_rows[:, 0]).to_pylist(), dtype=object)
    else:
        keys = np.asarray(key_col, dtype=object)[first_rows[:, 0]]
    signs = np.array([mode_from_key(str(k)).windings for k in keys], dtype=np.int64).reshape(len(keys), -1)
    if signs.shape[1] != n * (n - 1) // 2:
        raise DataError(f"{source}: mode keys have {signs.shape[1]} windings for {n} agents")
    return Episodes(n, run_ep, offsets, xyh, origins, destinations, edge_classes_from_signs(signs),
                    keys.astype(str))


def _shard_files(data_dir: Path) -> list[Path]:
    """The shards named by a store manifest (its ``shards`` list), else ``shards/*.parquet``."""
    manifest = read_manifest(data_dir)
    if isinstance(manifest.get("shards"), list) and manifest["shards"]:
        files = [data_dir / entry["file"] for entry in manifest["shards"]]
        missing = [str(f) for f in files if not f.is_file()]
        if missing:
            raise DataError(f"{data_dir}: the manifest names missing shards: {', '.join(missing[:3])}")
        return files
    files = sorted((data_dir / "shards").glob("*.parquet"))
    if not files:
        raise DataError(f"{data_dir}: no shards (expected {data_dir}/shards/shard-*.parquet)")
    return files


def _verify_store(data_dir: Path) -> None:
    """A store manifest (with ``schema_version``) is verified by :func:`mtp_sumo.data.store.open_dataset`
    (shard checksums and metadata) before any row is read."""
    if "schema_version" not in read_manifest(data_dir):
        return
    from mtp_sumo.data.store import StoreError, open_dataset

    try:
        open_dataset(data_dir)
    except StoreError as exc:
        raise DataError(str(exc)) from None


def _read_store(data_dir: Path) -> Episodes:
    """Read every shard (one at a time, only the needed columns) and concatenate."""
    import pyarrow.parquet as pq

    _verify_store(data_dir)
    parts: list[Episodes] = []
    for path in _shard_files(data_dir):
        table = pq.read_table(path, columns=COLUMNS)
        cols = {c: table.column(c).to_numpy() for c in COLUMNS if c != "mode_key"}
        cols["mode_key"] = table.column("mode_key")
        if len(cols["episode_id"]):
            parts.append(_from_frame(cols, str(path)))
    if not parts:
        raise DataError(f"{data_dir}: the shards hold no rows")
    return concat_episodes(parts)


def concat_episodes(parts: list[Episodes]) -> Episodes:
    """One :class:`Episodes` of several (their ``split_ids`` are not kept: a split is drawn per part)."""
    n = {p.n_agents for p in parts}
    if len(n) != 1:
        raise DataError(f"shards disagree on the agent count: {sorted(n)}")
    sizes = np.cumsum([0] + [len(p.xyh) for p in parts[:-1]])
    offsets = np.concatenate([p.offsets[:-1] + s for p, s in zip(parts, sizes)] + [[sum(len(p.xyh) for p in parts)]])
    run_starts = None
    if any(p.run_starts is not None for p in parts):
        run_starts = np.concatenate([np.zeros(len(p), np.int64) if p.run_starts is None else p.run_starts
                                     for p in parts])
    return Episodes(
        n.pop(), np.concatenate([p.episode_ids for p in parts]), offsets.astype(np.int64),
        np.concatenate([p.xyh for p in parts]), np.concatenate([p.origins for p in parts]),
        np.concatenate([p.destinations for p in parts]), np.concatenate([p.edge_classes for p in parts]),
        np.concatenate([p.mode_keys for p in parts]), run_starts)


def read_manifest(data_dir: Path | str) -> dict:
    path = Path(data_dir) / "manifest.json"
    if not path.is_file():
        raise DataError(f"{data_dir}: no manifest.json (not a dataset folder, or generation has not finished)")
    return json.loads(path.read_text())


def _cache_dir() -> Path:
    from mtp_sumo.resources import cache_dir

    return cache_dir("episodes")


def _fingerprint(data_dir: Path) -> str:
    h = hashlib.sha1(str(data_dir.resolve()).encode())
    h.update((data_dir / "manifest.json").read_bytes())
    for f in _shard_files(data_dir):
        st = f.stat()
        h.update(f"{f.name}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def load_episodes(data_dir: Path | str, cache: bool = True, n_agents: int | None = None,
                  cfg: WindowConfig = WindowConfig()) -> Episodes:
    """All episodes of the store at ``data_dir``; cached as .npz in the ``episodes`` folder of the
    user's cache (:func:`mtp_sumo.resources.cache_dir`; ``$MTP_SUMO_CACHE`` overrides it), keyed by
    the manifest and the shards' sizes and times.

    A flow store (a variable number of cars per episode) gives its scenes of ``n_agents`` cars
    (:func:`flow_episodes`, windows cut as ``cfg`` says), computed once per agent count and window
    config and cached the same way; ``n_agents`` is required there. A grid store's episodes have their
    own agent count: ``n_agents``, if given, must be it."""
    data_dir = Path(data_dir)
    read_manifest(data_dir)
    flows = is_flow_store(data_dir)
    if flows and n_agents is None:
        raise DataError(f"{data_dir}: a flow dataset (a variable number of cars per episode); its windows are "
                        "scenes around a focal car, of an agent count to be given (n_agents, --agents)")
    key = _fingerprint(data_dir) + (f"-scenes-{n_agents}-{cfg.past}-{cfg.future}-{cfg.stride}" if flows else "")
    path = _cache_dir() / f"{key}.npz" if cache else None
    if path is not None and path.is_file():
        z = np.load(path, allow_pickle=False)
        episodes = Episodes(int(z["n_agents"]), z["episode_ids"], z["offsets"], z["xyh"], z["origins"],
                            z["destinations"], z["edge_classes"], z["mode_keys"],
                            *(z[k] if k in z.files else None for k in ("run_starts", "split_ids")))
    else:
        episodes = flow_episodes(data_dir, n_agents, cfg) if flows else _read_store(data_dir)
        if path is not None:
            with atomic_path(path) as tmp, open(tmp, "wb") as f:
                np.savez(f, n_agents=episodes.n_agents,
                         **{k: v for k, v in asdict(episodes).items() if k != "n_agents" and v is not None})
    if n_agents is not None and episodes.n_agents != n_agents:
        raise DataError(f"{data_dir}: {episodes.n_agents}-agent episodes, but {n_agents} agents were asked for "
                        "(--agents)")
    return episodes


def split_episodes(episode_ids: np.ndarray, cfg: WindowConfig) -> dict[str, np.ndarray]:
    """Split episode ids 9:1 (``test_fraction``) into train/test, then carve ``val_fraction`` of the
    training episodes out as validation. A seeded permutation of the sorted unique ids, so the split
    depends only on the set of ids and the seed. Returns ``{"train", "val", "test"}`` -> sorted ids."""
    ids = np.unique(np.asarray(episode_ids, dtype=np.int64))
    perm = np.random.default_rng(cfg.split_seed).permutation(len(ids))
    n_test = int(round(cfg.test_fraction * len(ids)))
    if len(ids) >= 2 and cfg.test_fraction > 0:
        n_test = max(n_test, 1)
    test = ids[perm[:n_test]]
    rest = ids[perm[n_test:]]
    n_val = int(round(cfg.val_fraction * len(rest)))
    if len(rest) >= 2 and cfg.val_fraction > 0:
        n_val = max(n_val, 1)
    return {"train": np.sort(rest[n_val:]), "val": np.sort(rest[:n_val]), "test": np.sort(test)}


@dataclass
class Batch:
    """A batch of windows. Shapes: B windows, n agents, T = past + future steps.

    Attributes:
        xy: ``(B, n, T, 2)`` float32 positions (m), intersection frame.
        heading: ``(B, n, T)`` float32 (rad, counterclockwise from east).
        origins, destinations: ``(B, n)`` int64 arms.
        edge_classes: ``(B, n(n-1))`` int64 winding class per ordered edge (1 = +1).
        episode_ids: ``(B,)``; starts: ``(B,)`` step index of the window's first step within its run (a
            flow scene's: within its episode).
    """

    xy: np.ndarray
    heading: np.ndarray
    origins: np.ndarray
    destinations: np.ndarray
    edge_classes: np.ndarray
    episode_ids: np.ndarray
    starts: np.ndarray


class Windows:
    """An index of windows (episode row, flat start) over :class:`Episodes`, for one split.

    ``len(windows)`` windows; ``windows.batch(idx)`` gathers them with numpy fancy indexing.
    """

    def __init__(self, episodes: Episodes, episode_ids: np.ndarray | None, cfg: WindowConfig):
        self.episodes = episodes
        self.cfg = cfg
        self.n_agents = episodes.n_agents
        rows = np.arange(len(episodes))
        if episode_ids is not None:
            rows = rows[np.isin(episodes.episode_ids, episode_ids)]
        lengths = episodes.lengths[rows]
        counts = np.maximum(0, (lengths - cfg.length) // cfg.stride + 1)
        self.rows = np.repeat(rows, counts)
        local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
        self.local_starts = local * cfg.stride
        self.flat_starts = episodes.offsets[self.rows] + self.local_starts

    def __len__(self) -> int:
        return len(self.rows)

    def batch(self, idx: np.ndarray) -> Batch:
        idx = np.asarray(idx, dtype=np.int64)
        steps = self.flat_starts[idx][:, None] + np.arange(self.cfg.length)[None, :]
        seq = self.episodes.xyh[steps]  # (B, T, n, 3)
        seq = np.transpose(seq, (0, 2, 1, 3))
        r = self.rows[idx]
        e = self.episodes
        starts = self.local_starts[idx] + (0 if e.run_starts is None else e.run_starts[r])
        return Batch(np.ascontiguousarray(seq[..., :2]), np.ascontiguousarray(seq[..., 2]), e.origins[r],
                     e.destinations[r], e.edge_classes[r], e.episode_ids[r], starts)


#: in a training set made of several datasets (a family of junctions), the k-th dataset's episode ids
#: are shifted by k times this, so that ids stay unique (grid ids are far below it)
DATASET_ID_STRIDE = 1 << 40


def data_dirs(data_dir: Path | str | Sequence[Path | str]) -> list[Path]:
    """One dataset folder or several, as a list."""
    if isinstance(data_dir, (str, Path)):
        return [Path(data_dir)]
    dirs = [Path(d) for d in data_dir]
    if not dirs:
        raise DataError("no dataset folder given")
    return dirs


#: the agent count of a flow dataset's scenes when neither the caller nor a grid dataset beside it says one
DEFAULT_FLOW_AGENTS = 3


def load_splits(data_dir: Path | str | Sequence[Path | str], cfg: WindowConfig = WindowConfig(), cache: bool = True,
                n_agents: int | None = None) -> tuple[Episodes, dict[str, Windows]]:
    """Episodes of ``data_dir`` and their train/val/test :class:`Windows`.

    Several folders (a family of junctions, each its own dataset) are split each on its own, exactly as
    alone, then joined (ids shifted by :data:`DATASET_ID_STRIDE` per folder after the first): the first
    folder's test windows are the same whether it is trained on alone or in a family.

    Grid and flow datasets mix: a flow folder contributes its scenes of the set's agent count
    (:func:`load_episodes`), one window each, split by episode as a grid folder is. The agent count is
    ``n_agents`` if given (every grid folder must have it), else the first grid folder's, else
    :data:`DEFAULT_FLOW_AGENTS`."""
    parts: list[Episodes] = []
    split_ids: dict[str, list[np.ndarray]] = {"train": [], "val": [], "test": []}
    dirs = data_dirs(data_dir)
    flows = [is_flow_store(d) for d in dirs]
    loaded: dict[int, Episodes] = {}
    source = f"{n_agents} agents were asked for (--agents)"
    if n_agents is None:
        grid = next((k for k, f in enumerate(flows) if not f), None)
        if grid is None:
            n_agents = DEFAULT_FLOW_AGENTS
        else:
            loaded[grid] = load_episodes(dirs[grid], cache=cache)
            n_agents = loaded[grid].n_agents
            source = f"{dirs[grid]} has {n_agents}: a training set has one agent count"
    for k, d in enumerate(dirs):
        episodes = loaded[k] if k in loaded else load_episodes(d, cache=cache, n_agents=n_agents if flows[k] else None,
                                                               cfg=cfg)
        if episodes.n_agents != n_agents:
            raise DataError(f"{d}: {episodes.n_agents}-agent episodes, but {source}")
        split = split_episodes(episodes.episode_ids if episodes.split_ids is None else episodes.split_ids, cfg)
        if k:
            episodes = replace(episodes, episode_ids=episodes.episode_ids + k * DATASET_ID_STRIDE)
            split = {name: ids + k * DATASET_ID_STRIDE for name, ids in split.items()}
        parts.append(episodes)
        for name, ids in split.items():
            split_ids[name].append(ids)
    episodes = parts[0] if len(parts) == 1 else concat_episodes(parts)
    return episodes, {name: Windows(episodes, np.concatenate(ids), cfg) for name, ids in split_ids.items()}


def normalisation_stats(windows: Windows, max_windows: int = 20000, seed: int = 0) -> dict[str, float]:
    """Isotropic scales of the node attributes over (a sample of) ``windows``.

    Returns ``{"pos_scale": m, "disp_scale": m per step}``: the RMS of the x, y coordinates and of the
    per-step displacements dx, dy. The intersection centre is the origin, so no mean is removed.
    """
    if len(windows) == 0:
        raise DataError("no windows to compute normalisation statistics from (episodes shorter than "
                        f"{windows.cfg.length} steps?)")
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(windows), size=min(max_windows, len(windows)), replace=False)
    xy = windows.batch(np.sort(idx)).xy.astype(np.float64)
    disp = np.diff(xy, axis=2)
    return {"pos_scale": float(max(np.sqrt(np.mean(xy ** 2)), 1e-3)),
            "disp_scale": float(max(np.sqrt(np.mean(disp ** 2)), 1e-4))}


# ----------------------------------------------------------------------------- flow datasets: scenes
#: a car is in the focal car's lane when its centre is within this of the focal's heading line (m) ...
LANE_HALF_WIDTH_M = 1.75
#: ... and its heading within this of the focal's (rad, 45 degrees)
SAME_DIRECTION_RAD = np.pi / 4


def is_flow_store(data_dir: Path | str) -> bool:
    """Whether ``data_dir`` holds a flow dataset (store schema version 2: a variable number of cars per episode)."""
    from mtp_sumo.data.store import FLOW_SCHEMA_VERSION

    return read_manifest(data_dir).get("schema_version") == FLOW_SCHEMA_VERSION


@dataclass
class FlowTracks:
    """One flow episode's recorded cars (:mod:`mtp_sumo.data.flows`), samples flat per car.

    Attributes:
        episode_id: the episode.
        first_step: ``(N,)`` int64, each car's first recorded step.
        offsets: ``(N + 1,)`` int64; car ``c``'s samples are ``xyh[offsets[c]:offsets[c + 1]]``, one per step
            from ``first_step[c]`` on (a car is recorded over consecutive steps).
        xyh: ``(S, 3)`` float32: x_m, y_m (intersection frame), heading_rad.
        origins, destinations: ``(N,)`` int64 arm slots.
    """

    episode_id: int
    first_step: np.ndarray
    offsets: np.ndarray
    xyh: np.ndarray
    origins: np.ndarray
    destinations: np.ndarray

    def __len__(self) -> int:
        return len(self.first_step)

    @property
    def last_step(self) -> np.ndarray:
        """``(N,)``: each car's last recorded step."""
        return self.first_step + np.diff(self.offsets) - 1

    def covering(self, start: int, length: int) -> np.ndarray:
        """The cars recorded at every step of ``[start, start + length)``."""
        return np.flatnonzero((self.first_step <= start) & (self.last_step >= start + length - 1))

    def windows(self, cars: np.ndarray, start: int, length: int) -> np.ndarray:
        """``(len(cars), length, 3)``: each car's samples over ``[start, start + length)`` (they must cover them)."""
        cars = np.asarray(cars, np.int64)
        return self.xyh[(self.offsets[cars] + start - self.first_step[cars])[:, None] + np.arange(length)]

    def window(self, car: int, start: int, length: int) -> np.ndarray:
        """``(length, 3)``: car ``car``'s samples over ``[start, start + length)`` (it must cover them)."""
        return self.windows(np.array([car]), start, length)[0]


def iter_flow_tracks(data_dir: Path | str) -> Iterator[FlowTracks]:
    """Every episode of a flow dataset, in id order, one shard at a time (verified as the grid stores are)."""
    import pyarrow.parquet as pq

    data_dir = Path(data_dir)
    _verify_store(data_dir)
    if not is_flow_store(data_dir):
        raise DataError(f"{data_dir}: not a flow dataset (its episodes have a fixed agent count: load_episodes)")
    cols = ["episode_id", "agent", "step", "x_m", "y_m", "heading_rad", "origin", "destination"]
    for path in _shard_files(data_dir):
        t = pq.read_table(path, columns=cols)
        c = {name: t.column(name).to_numpy() for name in cols}
        ep, agent, step = c["episode_id"], c["agent"], c["step"]
        if len(ep) == 0:
            continue
        car_start = np.flatnonzero(np.r_[True, (ep[1:] != ep[:-1]) | (agent[1:] != agent[:-1])])
        car_end = np.r_[car_start[1:], len(ep)]
        if np.any(step[car_end - 1] - step[car_start] + 1 != car_end - car_start):
            raise DataError(f"{path}: a car's recorded steps are not consecutive")
        xyh = np.stack([c["x_m"], c["y_m"], c["heading_rad"]], -1).astype(np.float32)
        ep_of_car = ep[car_start]
        bounds = np.flatnonzero(np.r_[True, ep_of_car[1:] != ep_of_car[:-1], True])
        for a, b in zip(bounds[:-1], bounds[1:]):
            rows = car_start[a:b]
            lo, hi = rows[0], car_end[b - 1]
            yield FlowTracks(int(ep_of_car[a]), step[rows].astype(np.int64),
                             np.r_[rows, hi].astype(np.int64) - lo, xyh[lo:hi],
                             c["origin"][rows].astype(np.int64), c["destination"][rows].astype(np.int64))


@dataclass
class Scene:
    """A window of a flow episode around a focal car, as one :class:`Batch` row.

    Attributes:
        episode_id: the episode. start: the window's first step.
        cars: ``(n,)`` the scene's cars (``agent`` numbers): the focal car first, then its leader if it has
            one (``has_leader``), then the nearest others.
        xy: ``(n, T, 2)``, heading: ``(n, T)``, origins, destinations: ``(n,)``, as :class:`Batch`.
        edge_classes: ``(n(n-1),)`` winding class per ordered edge of the window's own mode (its pairs'
            winding numbers over the window; class 1 for clockwise, as the grid's labels).
    """

    episode_id: int
    start: int
    cars: np.ndarray
    has_leader: bool
    xy: np.ndarray
    heading: np.ndarray
    origins: np.ndarray
    destinations: np.ndarray
    edge_classes: np.ndarray


def _in_lane(xyh: np.ndarray, focal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each car's offset along the focal car's heading (m) and whether it is in the focal's lane: within
    :data:`LANE_HALF_WIDTH_M` of its heading line and heading within :data:`SAME_DIRECTION_RAD` of it."""
    h = float(focal[2])
    d = xyh[:, :2] - focal[None, :2]
    lon = d[:, 0] * np.cos(h) + d[:, 1] * np.sin(h)
    lat = -d[:, 0] * np.sin(h) + d[:, 1] * np.cos(h)
    turn = np.abs((xyh[:, 2] - h + np.pi) % (2 * np.pi) - np.pi)
    return lon, (np.abs(lat) <= LANE_HALF_WIDTH_M) & (turn <= SAME_DIRECTION_RAD)


def flow_scene(tracks: FlowTracks, focal: int, start: int, n_agents: int, cfg: WindowConfig = WindowConfig()
               ) -> Scene | None:
    """The scene of ``n_agents`` cars around car ``focal`` over the window ``[start, start + past + future)``;
    None where fewer than ``n_agents`` cars are recorded over the whole window (a graph needs every node at
    every step) or the focal car is not.

    Which cars, chosen at the window's present step (its last past step) among the cars recorded over the
    whole window: the focal car; its **leader**, the nearest car ahead of it in its lane (in front along its
    heading, within :data:`LANE_HALF_WIDTH_M` of its heading line, heading within
    :data:`SAME_DIRECTION_RAD` of its own), if there is one; then the **nearest** others by distance, leaving
    out its followers (cars behind it in its lane), which react to it but do not shape its path. At an
    unsignalised junction the cars a driver yields to or takes the gap from are those near it within the
    window's 4 s, so nearness stands for interaction; choosing by conflict zones would need the network."""
    length = cfg.length
    present = start + cfg.past - 1
    covering = tracks.covering(start, length)
    if focal not in covering or len(covering) < n_agents:
        return None
    others = covering[covering != focal]
    now = tracks.windows(others, present, 1)[:, 0]  # (len(others), 3)
    me = tracks.window(focal, present, 1)[0]
    lon, lane = _in_lane(now, me)
    dist = np.hypot(now[:, 0] - me[0], now[:, 1] - me[1])
    ahead = np.flatnonzero(lane & (lon > 0))
    chosen = [focal]
    leader = None
    if len(ahead):
        leader = int(others[ahead[np.argmin(lon[ahead])]])
        chosen.append(leader)
    rest = np.flatnonzero(~(lane & (lon <= 0)) & (others != (leader if leader is not None else -1)))
    rest = rest[np.lexsort((others[rest], dist[rest]))]  # nearest first; ties by car number
    chosen += [int(others[k]) for k in rest[:n_agents - len(chosen)]]
    if len(chosen) < n_agents:
        return None
    cars = np.array(chosen, np.int64)
    seq = tracks.windows(cars, start, length)  # (n, T, 3)
    lam = pairwise_winding_numbers(seq[..., :2])
    iu, ju = np.array(unordered_pairs(n_agents), np.int64).reshape(-1, 2).T
    signs = np.asarray(winding_sign(lam[iu, ju]), np.int64)
    return Scene(tracks.episode_id, start, cars, leader is not None, np.ascontiguousarray(seq[..., :2]),
                 np.ascontiguousarray(seq[..., 2]), tracks.origins[cars], tracks.destinations[cars],
                 edge_classes_from_signs(signs))


def flow_scenes(tracks: FlowTracks, n_agents: int, cfg: WindowConfig = WindowConfig()) -> Iterator[Scene]:
    """Every scene of an episode: each car as the focal car, at every window start (``cfg.stride`` apart,
    from its first recorded step) that its record covers and that has ``n_agents`` cars."""
    for focal in range(len(tracks)):
        first, last = int(tracks.first_step[focal]), int(tracks.last_step[focal])
        for start in range(first, last - cfg.length + 2, cfg.stride):
            scene = flow_scene(tracks, focal, start, n_agents, cfg)
            if scene is not None:
                yield scene


def scenes_batch(scenes: Sequence[Scene]) -> Batch:
    """Scenes of one size as a :class:`Batch` (``starts``: each window's first episode step)."""
    return Batch(np.stack([s.xy for s in scenes]), np.stack([s.heading for s in scenes]),
                 np.stack([s.origins for s in scenes]), np.stack([s.destinations for s in scenes]),
                 np.stack([s.edge_classes for s in scenes]), np.array([s.episode_id for s in scenes], np.int64),
                 np.array([s.start for s in scenes], np.int64))


def flow_episodes(data_dir: Path | str, n_agents: int, cfg: WindowConfig = WindowConfig()) -> Episodes:
    """A flow dataset's scenes of ``n_agents`` cars (:func:`flow_scenes` of every episode) as
    :class:`Episodes`: one run of ``cfg.length`` steps per scene, so that :class:`Windows` cuts exactly one
    window from each and a flow store joins grid stores in :func:`load_splits`.

    Each run keeps its flow episode's id (the split is by episode; ``split_ids`` holds every episode of the
    store, those without a scene too), its first step (``run_starts``) and its window's own mode (the
    scene's labels; a grid episode's label is its whole-episode mode). A store without a scene of that
    many cars is an error."""
    data_dir = Path(data_dir)
    if n_agents < 1:
        raise DataError(f"the agent count of a flow dataset's scenes must be at least 1, got {n_agents}")
    pair_edge = np.array([ordered_pairs(n_agents).index(p) for p in unordered_pairs(n_agents)], np.int64)
    parts: list[tuple[np.ndarray, ...]] = []  # per episode, its scenes stacked: a few arrays, not one per scene
    all_ids = []
    for tracks in iter_flow_tracks(data_dir):
        all_ids.append(tracks.episode_id)
        scenes = list(flow_scenes(tracks, n_agents, cfg))
        if scenes:
            b = scenes_batch(scenes)
            xyh = np.concatenate([b.xy, b.heading[..., None]], -1).transpose(0, 2, 1, 3)  # (S, T, n, 3)
            parts.append((xyh.reshape(-1, n_agents, 3), b.episode_ids, b.starts, b.origins, b.destinations,
                          b.edge_classes))
    if not parts:
        raise DataError(f"{data_dir}: no scene of {n_agents} cars recorded over {cfg.length} steps in any episode")
    xyh, ids, starts, origins, dests, classes = (np.concatenate(c) for c in zip(*parts))
    keys = np.array([mode_to_key(Mode(tuple(map(int, o)), tuple(map(int, d)), tuple(int(2 * c - 1) for c in e)))
                     for o, d, e in zip(origins, dests, classes[:, pair_edge])], dtype=str)
    return Episodes(n_agents, ids, np.arange(len(ids) + 1, dtype=np.int64) * cfg.length,
                    np.ascontiguousarray(xyh, dtype=np.float32), origins, dests, classes, keys, starts,
                    np.array(sorted(set(all_ids)), np.int64))

"""Distinct-mode sampling, filtering and the Predictor, on hand-made logits and small models."""

from __future__ import annotations

import copy
import numpy as np
import pytest
import torch

from mtp_sumo.model import build_modules
from mtp_sumo.model.checkpoint import BUNDLED_DIR, Checkpoint, load_checkpoint, save_checkpoint
from mtp_sumo.model.graph import CompleteGraph
from mtp_sumo.model.mtp import ModelConfig
from mtp_sumo.predict import Predictor, distinct_modes, fallback_modes
from mtp_sumo.topology import ordered_pairs

torch.set_num_threads(1)
BIG = 50.0


def logits_for(edge_classes, destinations):
    """One-hot-like logits ``(B, S, E, 2)``, ``(B, S, N, 4)`` whose argmax are the given classes."""
    ec = torch.as_tensor(edge_classes)
    dn = torch.as_tensor(destinations)
    return (torch.nn.functional.one_hot(ec, 2).float() * BIG, torch.nn.functional.one_hot(dn, 4).float() * BIG)


def test_distinct_modes_counts_filters_and_renormalises():
    graph = CompleteGraph(2)  # edges (0,1), (1,0)
    origins = torch.tensor([[0, 1]])
    samples_e = [[1, 1], [1, 1], [0, 0], [1, 0], [1, 1], [0, 0], [1, 1], [0, 0]]
    samples_d = [[2, 3], [2, 3], [2, 3], [2, 3], [0, 3], [2, 3], [2, 2], [1, 3]]
    # kept: 0, 1 (mode A: +, D=2,3), 2, 5 (mode B: -, D=2,3), 6 (mode C: +, D=2,2);
    # dropped: 3 (w01 != w10), 4 (agent 0 destination = origin), 7 (ego destination 1 != known 2)
    el, nl = logits_for([samples_e], [samples_d])
    window, ec, dn, prob, kept = distinct_modes(el, nl, origins, torch.tensor([2]), graph)
    assert kept.tolist() == [5]
    assert window.tolist() == [0, 0, 0]
    modes = [(tuple(e), tuple(d)) for e, d in zip(ec.tolist(), dn.tolist())]
    assert set(modes[:2]) == {((1, 1), (2, 3)), ((0, 0), (2, 3))}  # tied at 0.4, before C
    assert set(modes) == {((1, 1), (2, 3)), ((0, 0), (2, 3)), ((1, 1), (2, 2))}
    np.testing.assert_allclose(prob.numpy(), [0.4, 0.4, 0.2])
    assert prob[:2].tolist() == sorted(prob[:2].tolist(), reverse=True)
    # without the ego filter sample 7 counts too
    _, _, _, prob2, kept2 = distinct_modes(el, nl, origins, torch.tensor([-1]), graph)
    assert kept2.tolist() == [6] and abs(prob2.sum().item() - 1.0) < 1e-9


def test_distinct_modes_batched_over_scenes():
    graph = CompleteGraph(3)
    e = len(ordered_pairs(3))
    b, s = 4, 30
    g = torch.Generator().manual_seed(0)
    el = torch.randn(b, s, e, 2, generator=g)
    nl = torch.randn(b, s, 3, 4, generator=g)
    origins = torch.tensor([[0, 1, 2]] * b)
    window, ec, dn, prob, kept = distinct_modes(el, nl, origins, torch.full((b,), -1), graph)
    for w in range(b):
        rows = (window == w).nonzero().flatten()
        if kept[w] == 0:
            assert len(rows) == 0
            continue
        assert abs(prob[rows].sum().item() - 1.0) < 1e-9
        codes = {(tuple(ec[r].tolist()), tuple(dn[r].tolist())) for r in rows.tolist()}
        assert len(codes) == len(rows)  # unique
        assert (dn[rows] != origins[w]).all()
        assert (ec[rows] == ec[rows][:, graph.reverse]).all()
        # the batched answer equals the scene on its own
        _, ec1, dn1, prob1, _ = distinct_modes(el[w:w + 1], nl[w:w + 1], origins[w:w + 1], torch.tensor([-1]), graph)
        assert torch.equal(ec1, ec[rows]) and torch.equal(dn1, dn[rows]) and torch.allclose(prob1, prob[rows])


@pytest.mark.parametrize("n", [2, 3, 4])
def test_compiled_distinct_classes_give_the_numpy_definitions_arrays(n):
    """``distinct_classes`` (one compiled loop) returns exactly what the numpy reference does: the same
    scenes, classes, destinations, probabilities (ties in code order) and kept counts, with and without an
    ego destination, including scenes where no sample survives."""
    import reference
    from mtp_sumo.predict import distinct_classes

    graph = CompleteGraph(n)
    reverse = np.asarray(graph.reverse)
    rng = np.random.default_rng(n)
    for _ in range(60):
        b, s = int(rng.integers(1, 4)), int(rng.integers(1, 120))
        ec = rng.integers(0, 2, (b, s, len(reverse)))
        symmetric = rng.random((b, s)) < 0.8  # most samples consistent, the rest filtered out
        ec = np.where(symmetric[..., None], np.minimum(ec, ec[..., reverse]), ec)
        dn = rng.integers(0, 4, (b, s, n))
        origins, ego = rng.integers(0, 4, (b, n)), rng.integers(-1, 4, b)
        got = distinct_classes(ec, dn, origins, ego, reverse)
        want = reference.distinct_classes(ec, dn, origins, ego, reverse)
        for g, w in zip(got, want):
            assert g.shape == w.shape and np.array_equal(g, w)


def test_fallback_mode_respects_the_constraints():
    graph = CompleteGraph(2)
    el = torch.tensor([[[0.0, 3.0], [2.0, 0.0]]])  # (0,1) says +, (1,0) says - but weaker
    nl = torch.tensor([[[9.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0]]])  # agent 0 prefers its origin 0
    nl[0, 1, 1] = 5.0  # agent 1 prefers its origin 1
    ec, dn = fallback_modes(el, nl, torch.tensor([[0, 1]]), torch.tensor([3]), graph)
    assert ec.tolist() == [[1, 1]]
    assert dn[0, 0] == 3  # the known ego destination
    assert dn[0, 1] != 1


def _random_checkpoint(kind: str, n: int) -> Checkpoint:
    torch.manual_seed(0)
    cfg = ModelConfig(kind=kind, n_agents=n, pos_scale=30.0, disp_scale=0.5)
    mods = build_modules(cfg)
    for m in mods.values():
        m.eval()
    return Checkpoint(cfg, mods, {})


def history(n: int, steps: int = 15) -> np.ndarray:
    arms = np.array([[0.0, -1.0], [1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    h = np.zeros((n, steps, 4), dtype=np.float32)
    for i in range(n):
        d = 40.0 - 0.8 * np.arange(steps)
        h[i, :, :2] = arms[i][None] * d[:, None]
        h[i, :, 2] = np.arctan2(-arms[i][1], -arms[i][0])
        h[i, :, 3] = 8.0
    return h


@pytest.mark.parametrize("n", [2, 3, 4])
def test_predictor_returns_distinct_valid_modes(n):
    pred = Predictor(_random_checkpoint("mtp", n), samples=100, seed=1)
    origins = list(range(n))
    out = pred.predict(history(n), origins)
    m = len(out)
    assert m >= 1 and out.trajectories.shape == (m, n, 25, 2)
    assert abs(out.probabilities.sum() - 1.0) < 1e-9
    assert np.all(np.diff(out.probabilities) <= 1e-12)
    keys = {(md.destinations, md.windings) for md in out.modes}
    assert len(keys) == m
    for md in out.modes:
        assert md.origins == tuple(origins)
        assert all(d != o for d, o in zip(md.destinations, md.origins))
    ego = pred.predict(history(n), origins, ego_destination=2)
    assert all(md.destinations[0] == 2 for md in ego.modes)


@pytest.mark.parametrize("kind", ["mtp", "mtp-fc"])
def test_predictor_fast_path_matches_eager_and_batch_matches_single(kind):
    ck = _random_checkpoint(kind, 3)
    h = history(3)
    fast = Predictor(ck, seed=4, fast=True)
    a = fast.predict(h, [0, 1, 2])
    b = Predictor(ck, seed=4, fast=False).predict(h, [0, 1, 2])
    assert fast.backend == "numba"
    assert [md for md in a.modes] == [md for md in b.modes]
    np.testing.assert_allclose(a.probabilities, b.probabilities, atol=1e-12)
    np.testing.assert_allclose(a.trajectories, b.trajectories, atol=1e-4)
    # the reconstruction of a mode does not depend on the other scenes in the batch
    p = Predictor(ck, seed=4)
    batch = p.predict_batch(np.stack([h[:, :, :2], h[:, :, :2] + 1.0]), np.array([[0, 1, 2]] * 2))
    first = batch.scene(0, np.array([0, 1, 2]))
    direct = p.reconstruct(torch.from_numpy(h[None, :, :, :2]).expand(len(first), -1, -1, -1),
                           torch.from_numpy(batch.edge_classes[batch.window == 0]),
                           torch.from_numpy(batch.destinations[batch.window == 0]))
    np.testing.assert_allclose(first.trajectories, direct.numpy(), atol=1e-4)


@pytest.mark.parametrize("kind", ["mtp", "mtp-fc"])
@pytest.mark.parametrize("n", [2, 3, 4])
def test_bundled_models_take_the_compiled_path_with_the_same_numbers(kind, n):
    """The fast path is the one the bundled models take, and it computes the torch modules' function:
    within 1e-5 m of the float64 torch model for the same modes (the float32 torch model itself is
    about 2e-5 m from it: float32 rounding of positions of tens of metres)."""
    ck = load_checkpoint(BUNDLED_DIR / f"{kind}-{n}agents.pt")
    pred = Predictor(ck)
    assert pred.backend == "numba" and "fast_error" not in ck.inference
    assert ck.inference["fast_agreement"].ok and ck.inference["fast_agreement"].trajectory_m <= 5e-6
    g = torch.Generator().manual_seed(n)
    m, e = 6, n * (n - 1)
    # straight approaches 10-50 m out at up to about 10 m/s
    xy = torch.randn(m, n, 1, 2, generator=g) * 30 + torch.linspace(0, 1.4, 15).view(1, 1, 15, 1) \
        * torch.randn(m, n, 1, 2, generator=g) * 7
    ec = torch.randint(0, 2, (m, e), generator=g)
    dn = torch.randint(0, 4, (m, n), generator=g)
    fast = pred.reconstruct(xy, ec, dn).numpy()
    traj = copy.deepcopy(ck.modules["trajectory"]).double()
    with torch.inference_mode():
        exact = traj(xy.double(), ec, dn).numpy()
    assert np.abs(fast - exact).max() <= 1e-5
    mode = copy.deepcopy(ck.modules["mode"]).double()
    with torch.inference_mode():
        exact_params = mode.history_params(xy.double())
    for (mu, lv), (mu_x, lv_x) in zip(ck.inference["fast"].history_params(xy.numpy()), exact_params):
        assert np.abs(mu - mu_x.numpy()).max() <= 1e-5 and np.abs(lv - lv_x.numpy()).max() <= 1e-5


@pytest.mark.parametrize("kind", ["mtp", "mtp-fc"])
@pytest.mark.parametrize("n", [3, 4])
def test_modes_sharing_a_history_are_reconstructed_as_if_each_had_its_own(kind, n):
    """``scene=``: the compiled path computes G_en over a history once per edge / node variant, not once
    per mode. Two scenes, modes interleaved and repeated: the same trajectories as one history per mode
    (to float32 rounding) and as the float64 torch model (1e-5 m)."""
    ck = load_checkpoint(BUNDLED_DIR / f"{kind}-{n}agents.pt")
    pred = Predictor(ck)
    e = n * (n - 1)
    g = torch.Generator().manual_seed(10 + n)
    scenes = torch.randn(2, n, 1, 2, generator=g) * 30 + torch.linspace(0, 1.4, 15).view(1, 1, 15, 1) \
        * torch.randn(2, n, 1, 2, generator=g) * 7
    m = 9
    scene = np.array([0, 1, 0, 0, 1, 1, 0, 1, 0])
    ec = torch.randint(0, 2, (m, e), generator=g)
    dn = torch.randint(0, 4, (m, n), generator=g)
    ec[3], dn[3] = ec[0], dn[0]  # a repeated mode of scene 0
    ec[2] = ec[0]
    ec[2, 1] = 1 - ec[0, 1]  # differs from mode 0 in one edge's class only
    dn[2] = dn[0]
    shared = pred.reconstruct(scenes, ec, dn, scene=scene).numpy()
    own = pred.reconstruct(scenes[torch.from_numpy(scene)], ec, dn).numpy()
    assert np.abs(shared - own).max() <= 1e-6
    eager = Predictor(ck, fast=False).reconstruct(scenes, ec, dn, scene=scene).numpy()  # torch: one row per mode
    assert np.abs(shared - eager).max() <= 1e-4
    np.testing.assert_array_equal(shared[0], shared[3])
    traj = copy.deepcopy(ck.modules["trajectory"]).double()
    with torch.inference_mode():
        exact = traj(scenes[torch.from_numpy(scene)].double(), ec, dn).numpy()
    assert np.abs(shared - exact).max() <= 1e-5
    # what is shared: mode 2 adds one edge variant and one node variant (the receiver of edge 1) to mode 0's
    from mtp_sumo.model.fast import _variants

    fast = ck.inference["fast"]
    e_keys, _, e_row, v_keys, _, _, v_row = _variants(np.zeros(3, np.int64), ec[[0, 2, 3]].numpy(),
                                                       dn[[0, 2, 3]].numpy(), 1, fast.topo)
    assert len(e_keys) == e + 1 and len(v_keys) == n + 1
    receiver = int(fast.topo.receivers[1])
    assert [int(r) for r in v_row[n:2 * n]] == [int(v_row[i]) if i != receiver else n for i in range(n)]
    np.testing.assert_array_equal(e_row[:e], e_row[2 * e:])  # the repeated mode: the same variants
    with pytest.raises(IndexError, match="scene indices"):
        fast.reconstruct(scenes.numpy(), ec.numpy(), dn.numpy(), scene=np.full(m, 2))
    with pytest.raises(ValueError, match="modes of"):  # one scene index short
        fast.reconstruct(scenes.numpy(), ec.numpy(), dn.numpy(), scene=scene[:-1])
    with pytest.raises(ValueError, match="destinations in"):
        fast.reconstruct(scenes.numpy(), ec.numpy(), np.full_like(dn.numpy(), 4), scene=scene)


def test_a_failing_fast_path_is_logged_once_and_not_retried(monkeypatch, caplog):
    import mtp_sumo.model.fast as fast_module

    calls = []

    def broken(self, mode, trajectory):
        calls.append(1)
        raise RuntimeError("no compiler here")

    monkeypatch.setattr(fast_module.FastMTP, "__init__", broken)
    ck = _random_checkpoint("mtp", 2)
    h = history(2)
    with caplog.at_level("WARNING", logger="mtp_sumo.predict"):
        first = Predictor(ck, seed=3)
        outs = [first.predict(h, [0, 1]) for _ in range(3)]
        second = Predictor(ck, seed=3)  # shares the checkpoint: the failure is remembered
        outs.append(second.predict(h, [0, 1]))
    assert len(calls) == 1
    warnings = [r for r in caplog.records if "compiled inference unavailable" in r.getMessage()]
    assert len(warnings) == 1 and "no compiler here" in warnings[0].getMessage()
    assert first.backend == second.backend == "torch"
    eager = Predictor(ck, seed=3, fast=False).predict(h, [0, 1])
    np.testing.assert_allclose(outs[0].trajectories, eager.trajectories, atol=1e-6)


def _gelu_for_relu(model: dict) -> None:
    model["trajectory"].step.decoder.block.phi_v[2] = torch.nn.GELU()


def _ln_eps(model: dict) -> None:
    model["mode"].edge_cn[1].eps = 1e-3


def _own_forward(model: dict) -> None:
    relu = model["trajectory"].step.core.phi_e_out[1]
    relu.forward = lambda x: torch.nn.functional.gelu(x)


@pytest.mark.parametrize("change, names", [
    (_gelu_for_relu, "trajectory.step.decoder.block.phi_v.2 is a torch.nn.GELU where the compiled path computes "
                     "torch.nn.ReLU"),
    (_ln_eps, "mode.edge_cn.1 is LayerNorm(eps=0.001"),
    (_own_forward, "trajectory.step.core.phi_e_out.1 has a forward of its own"),
])
def test_a_module_the_kernels_do_not_implement_means_torch_said_once(change, names, caplog):
    """The compiled path implements ReLU, LayerNorms of eps 1e-5, the modules' own forwards: a model holding
    anything else (here MTP-fc's, whose core is a GraphNet block) runs in torch, with one warning naming the
    checkpoint and the module, and predicts what torch predicts."""
    path = BUNDLED_DIR / "mtp-fc-2agents.pt"
    ck = load_checkpoint(path)
    change(ck.modules)
    h = history(2)
    with caplog.at_level("WARNING", logger="mtp_sumo.predict"):
        pred = Predictor(ck, seed=3)
        got = [pred.predict(h, [0, 1]) for _ in range(2)]
        assert Predictor(ck, seed=3).backend == "torch"
    warnings = [r.getMessage() for r in caplog.records if r.name == "mtp_sumo.predict"]
    assert len(warnings) == 1 and str(path) in warnings[0] and names in warnings[0], warnings
    assert "LayoutError" in warnings[0] and "fast_agreement" not in ck.inference
    want = Predictor(ck, seed=3, fast=False)
    for out in got:
        expected = want.predict(h, [0, 1])
        assert out.modes == expected.modes
        np.testing.assert_array_equal(out.probabilities, expected.probabilities)
        np.testing.assert_array_equal(out.trajectories, expected.trajectories)


def _relu_computes_gelu(monkeypatch, ck) -> None:
    monkeypatch.setattr(torch.nn.ReLU, "forward", lambda self, x: torch.nn.functional.gelu(x))


def _weight_changed_after_packing(monkeypatch, ck) -> None:
    import mtp_sumo.model.fast as fast_module

    pack = fast_module.FastMTP.__init__

    def packed_then_changed(self, mode, trajectory):
        pack(self, mode, trajectory)
        with torch.no_grad():
            trajectory.step.decoder.head.bias += 0.05

    monkeypatch.setattr(fast_module.FastMTP, "__init__", packed_then_changed)


@pytest.mark.parametrize("kind", ["mtp", "mtp-fc"])
@pytest.mark.parametrize("change", [_relu_computes_gelu, _weight_changed_after_packing])
def test_a_function_changed_behind_the_same_modules_is_found_by_the_numeric_check(kind, change, monkeypatch,
                                                                                 caplog):
    """The same module types and settings, another function: every ReLU computing GELU, or a weight of the torch
    model changed after the compiled path copied the weights. The one deterministic call through both when the
    compiled path is built finds it; the predictor says so once (the checkpoint, the largest difference) and
    predicts what torch predicts."""
    path = BUNDLED_DIR / f"{kind}-2agents.pt"
    ck = load_checkpoint(path)
    change(monkeypatch, ck)
    h = history(2)
    with caplog.at_level("WARNING", logger="mtp_sumo.predict"):
        pred = Predictor(ck, seed=3)
        got = [pred.predict(h, [0, 1]) for _ in range(2)]
        assert Predictor(ck, seed=3).backend == "torch"
    warnings = [r.getMessage() for r in caplog.records if r.name == "mtp_sumo.predict"]
    assert len(warnings) == 1 and str(path) in warnings[0] and "differs from its torch model" in warnings[0], warnings
    agreement = ck.inference["fast_agreement"]
    assert not agreement.ok and agreement.trajectory_m > 1e-3
    assert f"trajectories differ by up to {agreement.trajectory_m:.3g} m" in warnings[0]
    want = Predictor(ck, seed=3, fast=False)
    for out in got:
        expected = want.predict(h, [0, 1])
        assert out.modes == expected.modes
        np.testing.assert_array_equal(out.probabilities, expected.probabilities)
        np.testing.assert_array_equal(out.trajectories, expected.trajectories)


def test_the_models_as_built_are_what_the_kernels_implement():
    from mtp_sumo.model.fast import layout_problem

    for kind in ("mtp", "mtp-fc"):
        assert layout_problem(build_modules(ModelConfig(kind=kind, n_agents=3))) is None
    model = build_modules(ModelConfig(kind="mtp", n_agents=3))
    model["mode"].node_cn.append(torch.nn.Dropout(0.1))
    assert layout_problem(model) == "mode.node_cn has 5 layers; the compiled path implements 4 or 3"
    model = build_modules(ModelConfig(kind="mtp", n_agents=3))
    model["trajectory"].cond.dest = torch.nn.Embedding(4, 8, max_norm=1.0)
    assert "trajectory.cond.dest is an Embedding with max_norm 1" in layout_problem(model)
    model = build_modules(ModelConfig(kind="mtp", n_agents=3))
    model["mode"].core.gru_v.register_forward_hook(lambda *args: None)
    assert layout_problem(model) == "mode.core.gru_v has forward hooks"
    model = build_modules(ModelConfig(kind="mtp", n_agents=3))

    class Linear(torch.nn.Linear):
        pass

    model["trajectory"].step.decoder.head = Linear(30, 2)
    problem = layout_problem(model)  # a subclass may compute something else
    assert problem.startswith("trajectory.step.decoder.head is a ")
    assert problem.endswith("<locals>.Linear, which the compiled path does not implement")


def test_predictor_uses_the_last_15_steps_and_checks_shapes():
    p = Predictor(_random_checkpoint("mtp", 2), seed=0)
    long = history(2, steps=30)
    a = p.predict(long, [0, 1])
    p2 = Predictor(_random_checkpoint("mtp", 2), seed=0)
    b = p2.predict(long[:, -15:], [0, 1])
    np.testing.assert_allclose(a.trajectories, b.trajectories, atol=1e-5)
    with pytest.raises(ValueError, match="history must be"):
        p.predict(history(3), [0, 1, 2])


def test_predictor_mfp_and_constant_velocity():
    mfp = Predictor(_random_checkpoint("mfp", 2))
    out = mfp.predict(history(2), [0, 1])
    assert out.modes is None and out.trajectories.shape == (3, 2, 25, 2)
    assert abs(out.probabilities.sum() - 1.0) < 1e-6
    cv = Predictor.constant_velocity(2).predict(history(2), [0, 1])
    assert len(cv) == 1 and out.trajectories.shape[1:] == cv.trajectories.shape[1:]
    np.testing.assert_allclose(cv.trajectories[0, 0, 0], history(2)[0, -1, :2] + [0.0, 0.8], atol=1e-4)


def test_saved_checkpoint_predicts_like_the_modules(tmp_path):
    ck = _random_checkpoint("mtp-fc", 3)
    path = save_checkpoint(tmp_path / "fc.pt", ck.config, ck.modules, {})
    a = Predictor(path, seed=2).predict(history(3), [0, 1, 2])
    b = Predictor(ck, seed=2).predict(history(3), [0, 1, 2])
    np.testing.assert_allclose(a.trajectories, b.trajectories, atol=1e-5)


@pytest.mark.parametrize("n", [2, 3, 4])
def test_bundled_models_load_and_predict(n):
    path = BUNDLED_DIR / f"mtp-{n}agents.pt"
    assert path.is_file(), f"bundled model {path} missing"
    assert path.stat().st_size < 1_000_000
    assert load_checkpoint(path).n_agents == n
    p = Predictor.bundled(n)
    out = p.predict(history(n), list(range(n)), ego_destination=2)
    assert len(out) >= 1 and abs(out.probabilities.sum() - 1) < 1e-9
    assert all(md.destinations[0] == 2 for md in out.modes)


def test_a_scene_from_another_arm_is_predicted_turned():
    """Agent 0 from the east: the scene is turned so that it comes from the south, and back."""
    ck = _random_checkpoint("mtp", 3)
    h = history(3)  # agents on arms 0, 1, 2
    turn = np.array([[0.0, -1.0], [1.0, 0.0]], dtype=np.float32)  # a quarter turn counterclockwise
    h_turned = h.copy()
    h_turned[:, :, :2] = h[:, :, :2] @ turn.T
    a = Predictor(ck, seed=3).predict(h, [0, 1, 2], ego_destination=2)
    b = Predictor(ck, seed=3).predict(h_turned, [1, 2, 3], ego_destination=3)
    assert len(a) == len(b)
    np.testing.assert_allclose(a.probabilities, b.probabilities)
    np.testing.assert_allclose(b.trajectories, a.trajectories @ turn.T, atol=1e-4)
    for ma, mb in zip(a.modes, b.modes):
        assert mb.origins == (1, 2, 3) and mb.windings == ma.windings
        assert mb.destinations == tuple((d + 1) % 4 for d in ma.destinations)


def test_latent_temperature_finds_more_modes_and_one_keeps_the_models_own():
    """A real three-agent scene (a test window of our SUMO data) where nearly all of the bundled model's
    samples fall on one mode: drawn twice as wide they reach several, the model's favourite still
    first; a temperature of 1 is exactly the default predictor."""
    import json
    from pathlib import Path

    scene = json.loads((Path(__file__).parent / "data" / "three_agent_scene.json").read_text())
    past = np.array(scene["past_xy_m"], np.float32)[None]
    origins, ego = np.array([scene["origins"]]), np.array([scene["destinations"][0]])
    default = Predictor.bundled(3, seed=5).predict_batch(past, origins, ego)
    same = Predictor.bundled(3, seed=5, latent_temperature=1.0).predict_batch(past, origins, ego)
    np.testing.assert_array_equal(same.edge_classes, default.edge_classes)
    np.testing.assert_array_equal(same.probabilities, default.probabilities)
    wide = Predictor.bundled(3, seed=5, latent_temperature=2.0).predict_batch(past, origins, ego)
    assert len(default.window) <= 2 and default.probabilities[0] >= 0.95
    assert len(wide.window) >= 4
    np.testing.assert_array_equal(wide.edge_classes[0], default.edge_classes[0])
    np.testing.assert_array_equal(wide.destinations[0], default.destinations[0])
    assert 0.5 < wide.probabilities[0] < 0.9 and abs(wide.probabilities.sum() - 1.0) < 1e-9
    with pytest.raises(ValueError, match="latent_temperature"):
        Predictor.bundled(3, latent_temperature=0.0)


def test_two_checkpoints_of_the_same_file_name_get_distinct_table_names(tmp_path):
    """evaluate-prediction keys its tables by name: the same file name in two folders must not collide."""
    import shutil

    from mtp_sumo.experiments.prediction import _names
    from mtp_sumo.model.checkpoint import bundled_checkpoints, load_checkpoint

    src = bundled_checkpoints(3)[0]
    (tmp_path / "new").mkdir()
    shutil.copy(src, tmp_path / "new" / src.name)
    names = _names([load_checkpoint(src), load_checkpoint(tmp_path / "new" / src.name)])
    assert len(set(names)) == 2, names


def test_compiled_activations_match_numpy():
    """The compiled path's exp / sigmoid (polynomial, so that its loops vectorise) and its GRU update
    (one division for z and n) against numpy's, over and beyond the clamped range."""
    from numba import njit

    from mtp_sumo.model import fast

    @njit
    def apply(x):
        out = np.empty((2, x.shape[0]))
        for i in range(x.shape[0]):
            out[0, i] = fast._exp(min(max(x[i], -20.0), 20.0))
            out[1, i] = fast._sigmoid(x[i])
        return out

    x = np.linspace(-30.0, 30.0, 60001)
    got = apply(x)
    assert np.max(np.abs(got[0] / np.exp(np.clip(x, -20.0, 20.0)) - 1.0)) < 1e-10
    assert np.max(np.abs(got[1] - 1.0 / (1.0 + np.exp(-x)))) < 1e-8

    rng = np.random.default_rng(0)
    rows, size = 500, 30
    gates_in, gates_h = rng.uniform(-30.0, 30.0, (2, rows, 3 * size))
    gates_in[:100] *= 0.1  # and many in the range where no clamp acts (inputs within +-6)
    gates_h[:100] *= 0.1
    h = rng.uniform(-1.5, 1.5, (rows, size))
    got = fast._gru(gates_in, gates_h, h)
    for clamp in (True, False):  # the clamps' own error (< 2.1e-9 per gate, times |W_hn h| <= 30 for r)
        lim = (lambda v, c: np.clip(v, -c, c)) if clamp else (lambda v, c: v)
        r = 1.0 / (1.0 + np.exp(-lim(gates_in[:, :size] + gates_h[:, :size], 20.0)))
        z = 1.0 / (1.0 + np.exp(-lim(gates_in[:, size:2 * size] + gates_h[:, size:2 * size], 20.0)))
        n = np.tanh(lim(gates_in[:, 2 * size:] + r * gates_h[:, 2 * size:], 10.0))
        assert np.max(np.abs(got - ((1.0 - z) * n + z * h))) < (1e-12 if clamp else 1e-7)


def test_compiled_layernorm_in_one_pass_matches_numpy_far_beyond_the_models_rows():
    """The compiled LayerNorm takes the variance in one pass (``E[x^2] - mean^2``), which loses about
    ``1e-16 * mean^2 / var`` of it: against numpy's two-pass LayerNorm then ReLU, to 1e-13 on rows with
    mean^2 / var up to 2 (the bundled models' rows have at most about 1.2) and to 1e-10 (float32 rounding
    is 6e-8) up to 1e4; a constant row (variance 0, where the one-pass form can go just below zero) gives
    the bias, not NaN."""
    from mtp_sumo.model import fast

    rng = np.random.default_rng(1)
    rows, d = 400, 30
    x = rng.normal(0.0, 1.0, (rows, d)) * rng.uniform(0.01, 3.0, (rows, 1))
    shift = rng.uniform(-1.0, 1.0, (rows, 1)) * x.std(axis=1, keepdims=True)
    x[rows // 2:] += 100.0 * shift[rows // 2:]  # half the rows with mean / std up to 100, half up to 1
    x[:rows // 2] += shift[:rows // 2]
    x[0] = 0.7  # a constant row
    g, b = rng.uniform(0.5, 1.5, d), rng.normal(0.0, 0.3, d)
    got = fast._ln_relu(x, (g, b))
    mean = x.mean(axis=1, keepdims=True)
    want = np.maximum((x - mean) / np.sqrt(x.var(axis=1, keepdims=True) + fast.LN_EPS) * g + b, 0.0)
    ratio = (mean[1:, 0] ** 2) / x[1:].var(axis=1)
    err = np.abs(got - want)[1:].max(axis=1)
    ordinary = ratio <= 2.0
    assert ordinary.sum() >= 100 and ratio.max() > 1e3
    assert err[ordinary].max() < 1e-13
    assert err.max() < 1e-10
    np.testing.assert_allclose(got[0], np.maximum(b, 0.0), rtol=0, atol=1e-12)  # no NaN from a variance < 0


@pytest.mark.parametrize("kind", ["mtp", "mtp-fc"])
@pytest.mark.parametrize("n", [2, 3, 4])
def test_compiled_sampling_gives_the_torch_decoders_classes(kind, n):
    """The compiled path computes the latent Gaussians and samples and decodes the latent modes itself
    (``FastMTP.history_params``, ``FastMTP.sample_classes``); on the bundled MTP and MTP-fc models the
    Gaussians are torch's (float32 rounding) and it gives the class torch's F_cn + argmax gives for every
    one of 10,000 samples."""
    pred = Predictor(load_checkpoint(BUNDLED_DIR / f"{kind}-{n}agents.pt"))
    fast, mode = pred._fast(), pred.ckpt.modules["mode"]
    assert fast is not None
    g = torch.Generator().manual_seed(n)
    xy = torch.randn(50, n, 1, 2, generator=g) * 30 + torch.linspace(0, 1.4, 15).view(1, 1, 15, 1) \
        * torch.randn(50, n, 1, 2, generator=g) * 7
    params = fast.history_params(xy.numpy())
    with torch.inference_mode():
        for (mu, lv), (mu_t, lv_t) in zip(params, mode.history_params(xy)):
            np.testing.assert_allclose(mu, mu_t.numpy(), rtol=0, atol=1e-4)
            np.testing.assert_allclose(lv, lv_t.numpy(), rtol=0, atol=1e-4)
    eps = [torch.randn((50, 200) + mu.shape[1:], generator=g).numpy() for mu, _ in params]
    scales = [np.exp(np.float32(0.5) * lv) for _, lv in params]
    edge_classes, destinations = fast.sample_classes(params, eps, scales)
    with torch.inference_mode():
        zs = [torch.from_numpy(mu[:, None] + e * s[:, None]) for (mu, _), e, s in zip(params, eps, scales)]
        el, nl = mode.decode(zs)
    assert np.array_equal(edge_classes, el.argmax(-1).numpy())
    assert np.array_equal(destinations, nl.argmax(-1).numpy())


def test_compiled_layers_compute_every_output_as_one_fused_chain_whatever_the_shapes():
    """``fast._linear`` (the register-blocked kernels of 4 rows by 4, 8 or 12 columns of 4-wide vectors, or
    8 or 16 of 8-wide ones, the last rows and columns overlapping, a batch of fewer rows repeating its
    last), with either vector width on any machine (8-wide ones are pairs of 4-wide operations without
    AVX-512): within 1e-12 of numpy on every shape around the block sizes (0 inputs, 1-3 outputs, row
    slices of a larger array included), and bit for bit the compiled loop ``_gemm_loop`` that the small
    layers used before, whose sums are the same fused chains; a row's result does not depend on the rows
    computed with it (so not on how many modes a call has)."""
    from mtp_sumo.model import fast

    rng = np.random.default_rng(0)
    assert fast.LANES in (4, 8)
    assert fast._linear(np.zeros((0, 5)), (np.ones((5, 30)), np.ones(30))).shape == (0, 30)
    for rows in (1, 2, 3, 4, 5, 7, 9, 13, 50):
        for d_in in (0, 1, 2, 20, 31):
            for d_out in (1, 2, 3, 4, 5, 7, 8, 9, 11, 12, 13, 15, 16, 17, 20, 30, 60, 121):
                big = rng.standard_normal((rows + 3, d_in))
                x = big[2:2 + rows]  # a row slice: rows contiguous, the row stride that of `big`
                wt, b = rng.standard_normal((d_in, d_out)), rng.standard_normal(d_out)
                got = fast._linear(x, (wt, b))
                assert got.shape == (rows, d_out)
                np.testing.assert_allclose(got, x @ wt + b, rtol=0, atol=1e-12 * max(1, d_in))
                np.testing.assert_array_equal(got, fast._gemm_loop(np.ascontiguousarray(x), wt, b))
                np.testing.assert_array_equal(got[-1:], fast._linear(x[-1:], (wt, b)))
                for lanes in (4, 8):
                    np.testing.assert_array_equal(fast._linear_lanes(x, (wt, b), lanes), got)
    with pytest.raises(ValueError, match="contiguous"):
        fast._linear(rng.standard_normal((6, 8))[:, ::2], (rng.standard_normal((4, 8)), np.zeros(8)))
    with pytest.raises(ValueError, match="width"):
        fast._linear(np.zeros((3, 5)), (np.zeros((4, 8)), np.zeros(8)))

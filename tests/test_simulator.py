"""The simulator, env_r2r.py (the task of Sec. 3.1; Sec. 4.1's dataset and metrics): the graph and shortest paths,
poses and the six actions, navigable locations, the shortest-path teacher, the state features, tokenizer and
vocabulary, episodes, the metrics (NE, SR, OSR, SPL, nDTW, CLS) and the official evaluator's agreement, the
baselines (stop, random, shortest), the loading checks, and support/r2r_tools.py's command line and download.

Hand cases run on the synthetic graph of conftest.py; the real-data tests check the simulator against numbers
that do not come from it: an independent re-implementation of the official R2R evaluator (an oracle for
`score`), the figures of ../shared/r2r/README.md and docs/simulator.md, and the paper. The vectorised step and
the teacher's table are checked against their definitions (r2r_tools.teacher_action, the teacher's plain form,
and the rules of the actions) on every scan."""
import base64
import functools
import hashlib
import heapq
import http.server
import json
import math
import os
import re
import shutil
import subprocess
import sys
import threading

import numpy as np
import pytest

import conftest
import env_r2r as E
from support import r2r_tools

ROOT = conftest.ROOT


SIMULATOR_DOC = os.path.join(ROOT, "docs", "simulator.md")  # its tables are checked against the code


def synth_world(d, splits="val_seen", **kw):
    return E.load(d, splits, **kw)


def gi(world, vp, scan=conftest.SCAN_A):
    return world.vp(scan, vp)


def teacher(world, vp, view, goal):
    vp, goal = np.array([gi(world, vp)]), np.array([gi(world, goal)])
    return int(r2r_tools.teacher_action(world, vp, np.array([view]), goal)[0])


def view_of(heading_deg, level=1):
    return heading_deg // 30 + 12 * level


def place(env, vps, views):
    """Put the batch's agents at given global viewpoints and views (after reset)."""
    env.vp, env.view = np.array(vps), np.array(views)
    return env.observe()


# ----------------------------------------------------------------------------------------------------------
# Graph and shortest paths


def test_graph_keeps_included_viewpoints_and_their_edges(synth_dir):
    w, _, _ = synth_world(synth_dir)
    assert w.vp_ids == ["a0", "a1", "a2", "a3", "a4", "a5", "a6", "a7", "b0", "b1", "b2"]  # a8 left out
    assert list(w.n_of) == [8, 3] and list(w.off) == [0, 8]
    pos, adj, _ = w.graph[conftest.SCAN_A]
    assert adj.sum() == 2 * 8 and (adj == adj.T).all()
    assert w.is_edge(np.array([gi(w, "a0")]), np.array([gi(w, "a5")]))[0]
    assert not w.is_edge(np.array([gi(w, "a0")]), np.array([gi(w, "a6")]))[0]
    b0, b2 = gi(w, "b0", conftest.SCAN_B), gi(w, "b2", conftest.SCAN_B)
    assert w.distance(np.array([b0]), np.array([b2]))[0] == pytest.approx(
        math.dist(conftest.POS_B["b0"], conftest.POS_B["b1"]) + math.dist(conftest.POS_B["b1"], conftest.POS_B["b2"]))
    assert w.next_hop(np.array([b0]), np.array([b2]))[0] == gi(w, "b1", conftest.SCAN_B)
    # a0 -> a4 directly (3 m) is shorter than through a1 (2 + 1.19 m)
    assert w.next_hop(np.array([gi(w, "a1")]), np.array([gi(w, "a3")]))[0] == gi(w, "a0")
    assert w.next_hop(np.array([gi(w, "a0")]), np.array([gi(w, "a4")]))[0] == gi(w, "a4")
    path = [conftest.POS_A[v] for v in ("a6", "a5", "a0", "a3", "a7")]
    assert w.distance(np.array([gi(w, "a6")]), np.array([gi(w, "a7")]))[0] == pytest.approx(
        sum(math.dist(p, q) for p, q in zip(path[:-1], path[1:])))
    # the features went to the session's cache ($R2R_CACHE), not into the data directory
    assert not os.path.exists(os.path.join(synth_dir, "features"))
    assert os.path.isfile(E.geometry_cache_path(os.environ["R2R_CACHE"], "synthA", w.graph["synthA"]))


def _weights(pos, adj):
    return np.where(adj, np.linalg.norm(pos[:, None] - pos[None], axis=-1), np.inf)


def _random_graph(seed, n=40):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0, 20, (n, 3))
    adj = rng.random((n, n)) < 0.08
    adj = adj | adj.T
    np.fill_diagonal(adj, False)
    adj[:, :3] = adj[:3, :] = False  # three unreachable viewpoints
    return _weights(pos, adj)


def _same_paths(a, b):
    (d1, x1), (d2, x2) = a, b
    assert np.array_equal(np.isfinite(d1), np.isfinite(d2))
    np.testing.assert_allclose(d1[np.isfinite(d1)], d2[np.isfinite(d2)], rtol=0, atol=1e-9)
    assert np.array_equal(x1, x2)


def test_shortest_paths_scipy_and_numpy_fallback_agree(synth_dir):
    pytest.importorskip("scipy")
    w, _, _ = synth_world(synth_dir)
    pos, adj, _ = w.graph[conftest.SCAN_A]
    graphs = [_weights(pos, adj)] + [_random_graph(s) for s in range(3)]
    for wt in graphs:
        _same_paths(E.shortest_paths(wt), E.shortest_paths(wt, use_scipy=False))
    d, x = E.shortest_paths(graphs[1], use_scipy=False)
    assert (x[3:, :3] == -1).all() and np.isinf(d[3:, :3]).all() and (np.diag(x) == np.arange(len(x))).all()
    w2, _, _ = synth_world(synth_dir, use_scipy=False)
    assert np.array_equal(w.next_flat, w2.next_flat)
    np.testing.assert_allclose(w.dist_flat, w2.dist_flat, rtol=0, atol=1e-9)


def test_shortest_paths_without_scipy_importable(synth_dir, monkeypatch):
    w, _, _ = synth_world(synth_dir)
    pos, adj, _ = w.graph[conftest.SCAN_A]
    graphs = [_weights(pos, adj), _random_graph(7)]
    want = [E.shortest_paths(g, use_scipy=False) for g in graphs]
    for name in ("scipy", "scipy.sparse", "scipy.sparse.csgraph"):
        monkeypatch.setitem(sys.modules, name, None)  # "import scipy" now raises ImportError
    with pytest.raises(ImportError):
        from scipy.sparse import csgraph  # noqa: F401
    for g, ref in zip(graphs, want):
        _same_paths(E.shortest_paths(g), ref)
    w2, _, _ = synth_world(synth_dir)
    assert np.array_equal(w.next_flat, w2.next_flat)


def test_env_imports_numpy_only():
    code = "import sys, env_r2r; print(sorted(m for m in ('torch', 'scipy') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


# ----------------------------------------------------------------------------------------------------------
# Navigable locations and forward targets


def test_forward_targets_by_hand(synth_dir):
    w, _, _ = synth_world(synth_dir)
    name = lambda g: w.vp_ids[g] if g >= 0 else None  # noqa: E731
    a0 = gi(w, "a0")
    # a0's neighbours lie at headings a1 0, a4 15, a2 95, a3 182, a5 265 (half HFOV 40 degrees)
    want = ["a1", "a4", "a2", "a2", "a2", "a3", "a3", "a3", "a5", "a5", "a5", "a1"]
    for level in range(3):  # navigability is horizontal: the same for every elevation
        assert [name(w.fwd[a0, h + 12 * level]) for h in range(12)] == want
    _, in_view = E.forward_targets(*w.graph[conftest.SCAN_A][:2])
    # heading 0: a1 (0 off) and a4 (15 off) in view, sorted by angle: a1 first
    assert set(np.flatnonzero(in_view[0, 12])) == {1, 4} and w.fwd[a0, 12] == 1
    # heading 30: a1 (30 off) and a4 (15 off): a4 is nearer the centre
    assert set(np.flatnonzero(in_view[0, 13])) == {1, 4} and w.fwd[a0, 13] == 4
    # heading 60: a4 (45 off) is out, a2 (35 off) in; heading 150: a2 (55) out, a3 (32) in
    assert set(np.flatnonzero(in_view[0, 14])) == {2} and set(np.flatnonzero(in_view[0, 17])) == {3}
    # the dead end a7 sees its only neighbour a3 (heading 2) from headings 330, 0, 30 only
    a7 = gi(w, "a7")
    assert [h for h in range(12) if w.fwd[a7, 12 + h] >= 0] == [0, 1, 11]
    assert set(w.fwd[a7]) == {-1, gi(w, "a3")}


def test_sort_uses_elevation_too():
    # two neighbours 10 degrees either side of the view centre; the one at the camera's height wins
    pos = np.array([[0, 0, 0], [2 * math.sin(math.radians(10)), 2 * math.cos(math.radians(10)), 1.5],
                    [-2 * math.sin(math.radians(10)), 2 * math.cos(math.radians(10)), 0.0]])
    adj = np.array([[0, 1, 1], [1, 0, 0], [1, 0, 0]], dtype=bool)
    fwd, in_view = E.forward_targets(pos, adj)
    assert in_view[0, 12, 1] and in_view[0, 12, 2]
    assert fwd[0, 12] == 2  # level camera: a2 (10, 0) is nearer than a1 (10, 37)
    assert fwd[0, 24] == 1  # camera up 30: a1 (10, 7) is nearer than a2 (10, -30)


# ----------------------------------------------------------------------------------------------------------
# Actions


@pytest.fixture
def synth_env(synth_dir):
    w, ep, vocab = synth_world(synth_dir)
    env = E.R2RBatch(w, ep, batch_size=3, max_steps=20)
    env.reset([0, 3, 6])
    return env


def test_turning_right_gives_the_next_views_features(synth_dir):
    w, ep, _ = synth_world(synth_dir)
    env = E.R2RBatch(w, ep, batch_size=3, max_steps=1000)
    env.reset([0, 3, 6])
    a0 = gi(w, "a0")
    for level in range(3):
        for h in range(12):
            obs = place(env, [a0, a0, a0], [h + 12 * level] * 3)
            np.testing.assert_array_equal(obs["feature"], w.feats[[a0] * 3, [h + 12 * level] * 3])
            obs = env.step([E.RIGHT, E.LEFT, E.UP])
            np.testing.assert_array_equal(obs["feature"][0], w.feats[a0, (h + 1) % 12 + 12 * level])
            np.testing.assert_array_equal(obs["feature"][1], w.feats[a0, (h - 1) % 12 + 12 * level])
            assert obs["view"][2] == h + 12 * min(level + 1, 2)
    assert not np.array_equal(w.feats[a0, 12], w.feats[a0, 13])  # the views differ


def test_up_at_top_and_down_at_bottom_are_noops_that_count(synth_dir):
    w, ep, _ = synth_world(synth_dir)
    env = E.R2RBatch(w, ep, batch_size=2, max_steps=4)
    obs = env.reset([0, 1])
    assert list(obs["view"]) == [12, 12]  # heading 0, camera level
    for t, (want0, want1) in enumerate([(24, 0), (24, 0), (24, 0), (24, 0)]):
        obs = env.step([E.UP, E.DOWN])
        assert list(obs["view"]) == [want0, want1] and env.t == t + 1
        assert list(obs["vp"]) == [0, 0]
    assert obs["ended"].all()  # the no-op steps counted toward max_steps
    traj = env.trajectories()
    assert [len(r["trajectory"]) for r in traj] == [5, 5]
    assert traj[0]["trajectory"][-1] == ["a0", 0.0, pytest.approx(math.radians(30))]
    assert traj[1]["trajectory"][-1] == ["a0", 0.0, pytest.approx(-math.radians(30))]


def test_forward_unavailable_leaves_the_state(synth_env):
    env, w = synth_env, synth_env.world
    a7 = gi(w, "a7")
    obs = place(env, [a7, a7, a7], [view_of(180), view_of(0), view_of(90, 2)])
    assert list(obs["can_forward"]) == [False, True, False]
    obs = env.step([E.FORWARD] * 3)
    assert list(obs["vp"]) == [a7, gi(w, "a3"), a7]
    assert list(obs["view"]) == [view_of(180), view_of(0), view_of(90, 2)]  # heading, elevation kept


def test_forward_goes_to_navigable_location_1_keeping_the_view(synth_env):
    env, w = synth_env, synth_env.world
    a0 = gi(w, "a0")
    place(env, [a0] * 3, [view_of(0), view_of(30, 0), view_of(270, 2)])
    obs = env.step([E.FORWARD] * 3)
    assert [w.vp_ids[v] for v in obs["vp"]] == ["a1", "a4", "a5"]
    assert list(obs["view"]) == [view_of(0), view_of(30, 0), view_of(270, 2)]


def test_stop_ends_and_ended_episodes_stay(synth_env):
    env = synth_env
    obs = env.step([E.STOP, E.LEFT, E.FORWARD])
    assert list(obs["ended"]) == [True, False, False]
    vp0, view0 = obs["vp"][0], obs["view"][0]
    obs = env.step([E.FORWARD, E.STOP, E.STOP])
    assert obs["ended"].all() and obs["vp"][0] == vp0 and obs["view"][0] == view0
    assert (obs["teacher"] == E.STOP).all()
    assert [len(r["trajectory"]) for r in env.trajectories()] == [2, 3, 3]


def test_episodes_end_at_max_steps(synth_dir):
    w, ep, _ = synth_world(synth_dir)
    env = E.R2RBatch(w, ep, batch_size=len(ep), max_steps=5)
    obs = env.reset(np.arange(len(ep)))
    for t in range(5):
        assert not obs["ended"].any()
        obs = env.step(np.full(len(ep), E.LEFT))
    assert obs["ended"].all() and env.t == 5
    assert all(len(r["trajectory"]) == 6 for r in env.trajectories())


def test_reset_starts_at_the_task_heading_and_reports_the_episode(synth_dir):
    w, ep, vocab = synth_world(synth_dir)
    env = E.R2RBatch(w, ep, batch_size=len(ep))
    obs = env.reset(np.arange(len(ep)))
    # val_seen headings: 0, pi (heading step 6), pi/2 (step 3); elevation 0
    assert list(obs["view"]) == [12] * 3 + [18] * 3 + [15] * 3
    assert obs["feature"].shape == (len(ep), E.GEOMETRY_DIM) and obs["feature"].dtype == np.float32
    pa = conftest.POS_A
    np.testing.assert_allclose(obs["distance"][:3], math.dist(pa["a0"], pa["a5"]) + math.dist(pa["a5"], pa["a6"]))
    assert obs["instr"].shape == (len(ep), obs["instr_len"].max())
    assert (obs["instr"][np.arange(len(ep)), obs["instr_len"] - 1] == E.EOS).all()
    assert set(obs) >= {"feature", "teacher", "can_forward", "ended", "distance", "instr", "instr_len", "view", "vp"}


def test_training_batches_resume_from_state_dict(synth_dir):
    w, ep, _ = synth_world(synth_dir)
    env = E.R2RBatch(w, ep, batch_size=4, seed=3)
    env.reset()
    state = json.loads(json.dumps(env.state_dict()))  # the state survives a JSON checkpoint
    a = [env.reset()["vp"].tolist() + list(env.idx) for _ in range(5)]
    env2 = E.R2RBatch(w, ep, batch_size=4, seed=99)
    env2.load_state_dict(state)
    assert [env2.reset()["vp"].tolist() + list(env2.idx) for _ in range(5)] == a


# ----------------------------------------------------------------------------------------------------------
# Teacher


def test_teacher_hand_cases(synth_dir):
    w, _, _ = synth_world(synth_dir)
    assert teacher(w, "a0", view_of(0), "a0") == E.STOP  # at the goal
    assert teacher(w, "a6", view_of(90, 0), "a6") == E.STOP
    # next hop in view: turn toward it while it is more than 30 degrees off, then go
    assert teacher(w, "a0", view_of(60), "a2") == E.RIGHT  # a2 35 degrees to the right
    assert teacher(w, "a0", view_of(300), "a5") == E.LEFT  # a5 35 degrees to the left
    assert teacher(w, "a0", view_of(120), "a2") == E.FORWARD  # a2 25 degrees to the left
    # then the camera: a5 is 45 degrees up
    assert teacher(w, "a0", view_of(270), "a5") == E.UP
    assert teacher(w, "a0", view_of(270, 2), "a5") == E.FORWARD
    assert teacher(w, "a0", view_of(240), "a6") == E.UP  # toward the next hop a5, 25 off: only up
    assert teacher(w, "a5", view_of(90), "a0") == E.DOWN  # a0 45 degrees down
    assert teacher(w, "a5", view_of(90, 0), "a0") == E.FORWARD
    assert teacher(w, "a5", view_of(270, 2), "a6") == E.DOWN  # a6 is 6 degrees down, the camera 30 up
    # next hop not in view: level the camera first, then turn by the shorter side
    assert teacher(w, "a0", view_of(0, 0), "a3") == E.UP
    assert teacher(w, "a0", view_of(0, 2), "a3") == E.DOWN
    assert teacher(w, "a0", view_of(0), "a5") == E.LEFT  # a5 at 265: 95 to the left
    assert teacher(w, "a0", view_of(0), "a2") == E.RIGHT  # a2 at 95: 95 to the right
    assert teacher(w, "a0", view_of(0), "a3") == E.LEFT  # a3 at 182: 178 to the left
    assert teacher(w, "a0", view_of(210), "a2") == E.LEFT  # 115 to the left
    assert teacher(w, "a7", view_of(180), "a0") == E.LEFT  # a3 at 2 from a7: 178 to the left


def test_teacher_forward_can_land_off_its_path(synth_dir):
    w, _, vocab = synth_world(synth_dir)
    # a0 -> a4, heading 0: a4 is 15 degrees off, so the teacher says forward, which goes to a1 (0 off)
    ep = E.Episodes(w, [conftest.task(40, conftest.SCAN_A, ["a0", "a4"], conftest.POS_A, 0.0, n_instr=1)], vocab)
    env = E.R2RBatch(w, ep, 1)
    env.reset([0])
    actions = []
    while not env.ended.all():
        actions.append(int(env.observe()["teacher"][0]))
        env.step(actions[-1:])
    # a1 -> a4 is 41 degrees off heading 0: turn right once, forward, stop
    assert actions == [E.FORWARD, E.RIGHT, E.FORWARD, E.STOP]
    assert [p[0] for p in env.trajectories()[0]["trajectory"]] == ["a0", "a1", "a1", "a4", "a4"]
    st = r2r_tools.teacher_stats(w, ep)
    assert st == {"episodes": 1, "reach_20": 1.0, "reach_any": 1.0, "mean_actions": 4.0, "SR_20": 1.0,
                  "forward_off_path": 0.5}
    st = r2r_tools.teacher_stats(w, ep, max_steps=2, cap=2)  # cut before it arrives: counts as not reaching
    assert st["reach_20"] == st["reach_any"] == 0.0 and math.isnan(st["mean_actions"]) and st["SR_20"] == 1.0


def test_teacher_rollouts_reach_every_synthetic_goal(synth_dir):
    w, ep, _ = synth_world(synth_dir)
    env = E.R2RBatch(w, ep, batch_size=4)
    m, per = E.score(w, ep, r2r_tools.run_agent(env, "teacher", np.arange(len(ep))))
    assert m["SR"] == 1.0 and m["NE"] == 0.0 and m["SPL"] == pytest.approx(1.0)
    st = r2r_tools.teacher_stats(w, ep)
    assert st["reach_20"] == st["reach_any"] == st["SR_20"] == 1.0 and st["forward_off_path"] == 0.0


# ----------------------------------------------------------------------------------------------------------
# The teacher's thresholds, by hand


class OneHop:
    """A stand-in World for teacher_action: viewpoint 0 at the origin, each goal adjacent to it."""

    def __init__(self, *targets):
        self.pos = np.array([[0.0, 0.0, 0.0]] + [list(t) for t in targets])

    def next_hop(self, vp, goal):
        return goal


def test_teacher_thresholds_by_hand():
    """Turn while the next hop is more than 30 degrees off, tilt while it is more than 30 degrees up or down
    (unless the camera is already at the top or the bottom), elevations from the horizontal distance.
    Planted bugs caught: thresholds of 25.7 degrees (pi / 7); tilting up at the top or down at the bottom;
    the elevation from the wrong coordinates; actions not int64."""
    def at(h, dxy, elev):
        r = math.radians(h)
        return (dxy * math.sin(r), dxy * math.cos(r), dxy * math.tan(math.radians(elev)))
    w = OneHop(at(28, 2, 0), at(-28, 2, 0), at(0, 2, 28), at(0, 2, -28), at(0, 2, 65), at(0, 2, -65), at(0, 2, 35),
               (1.97, 0.35, 0.9), (0.35, 1.97, 1.0))
    level, up, down = 12, 24, 0  # heading 0 at the three camera elevations; view 15 looks at heading 90
    cases = [(1, level, E.FORWARD), (2, level, E.FORWARD), (3, level, E.FORWARD), (4, level, E.FORWARD),
             (5, up, E.FORWARD), (6, down, E.FORWARD), (7, level, E.UP), (7, up, E.FORWARD), (6, level, E.DOWN),
             (8, 15, E.FORWARD),  # 10 degrees right of heading 90, 24 degrees up (0.9 m over 2 m)
             (9, level, E.FORWARD)]  # 10 degrees right of heading 0, 26.6 degrees up (1 m over 2 m)
    got = r2r_tools.teacher_action(w, np.zeros(len(cases), np.int64), np.array([v for _, v, _ in cases]),
                                   np.array([g for g, _, _ in cases]))
    assert got.dtype == np.int64 and got.tolist() == [a for _, _, a in cases]


# ----------------------------------------------------------------------------------------------------------
# Features


def test_geometry_features_shape_range_determinism_and_cache(synth_dir, tmp_path):
    cache = str(tmp_path / "cache")
    w, _, _ = synth_world(synth_dir, cache_dir=cache)
    f = E.geometry_features(*w.graph[conftest.SCAN_A])
    assert f.shape == (8, E.N_VIEWS, E.GEOMETRY_DIM) and f.dtype == np.float32
    assert w.feats.shape == (11, E.N_VIEWS, E.GEOMETRY_DIM) and w.feature_dim == E.GEOMETRY_DIM
    assert f.min() >= 0 and f.max() <= 1 and f.max() > 0
    np.testing.assert_array_equal(E.geometry_features(*w.graph[conftest.SCAN_A]), f)
    np.testing.assert_array_equal(w.feats[:8], f)
    # 80-82: the elevation one-hot of each view; 24: the forward target exists
    np.testing.assert_array_equal(w.feats[:, :, 80:83], np.broadcast_to(np.eye(3)[np.arange(36) // 12], (11, 36, 3)))
    np.testing.assert_array_equal(w.feats[:, :, 24], w.fwd >= 0)
    path = E.geometry_cache_path(cache, conftest.SCAN_A, w.graph[conftest.SCAN_A])
    assert os.path.isfile(path)
    w2, _, _ = synth_world(synth_dir, cache_dir=cache)
    np.testing.assert_array_equal(w2.feats, w.feats)
    with open(path, "wb") as fh:
        fh.write(b"not a numpy file")
    w3, _, _ = synth_world(synth_dir, cache_dir=cache)  # a damaged cache is recomputed
    np.testing.assert_array_equal(w3.feats, w.feats)
    assert not os.path.exists(os.path.join(synth_dir, "features"))  # tests never cache into the data


def test_none_features_are_zeros(synth_dir):
    w, _, _ = synth_world(synth_dir, features="none")
    assert w.feats.shape == (11, 36, E.GEOMETRY_DIM) and not w.feats.any()


def test_the_view_feature_holds_nothing_from_outside_the_frustum(synth_dir):
    """features=view: a viewpoint behind the camera, moved further away, changes no dimension of that view's
    feature, though it changes the full geometric one (what is beside and behind the agent). Planted bug
    caught: VIEW_DIMS taking the sector histograms (dims 0-23, 32-63) as well."""
    world = E.World(synth_dir, [conftest.SCAN_A], features="none")
    pos, adj, vis = (np.array(a) for a in world.graph[conftest.SCAN_A])
    i, hk = 0, E.view_angles()[0]  # view headings (V,)
    d = pos - pos[i]
    heading = np.arctan2(d[:, 0], d[:, 1])  # (N,) of every viewpoint seen from i
    moved = 0
    for j in range(1, len(pos)):
        behind = np.abs(E.wrap(heading[j] - hk)) > 2.2  # (V,) views whose camera faces away from j (> 126 deg)
        if not behind.any():
            continue
        far = pos.copy()
        far[j] = pos[i] + 2 * d[j]  # the same direction, twice as far: still behind those views
        before, after = E.geometry_features(pos, adj, vis)[i], E.geometry_features(far, adj, vis)[i]  # (V, F)
        np.testing.assert_array_equal(before[behind][:, E.VIEW_DIMS], after[behind][:, E.VIEW_DIMS])
        moved += not np.array_equal(before[behind], after[behind])
    assert moved > 0  # the test saw a change that the view feature leaves out
    view = E.World(synth_dir, [conftest.SCAN_A], features="view").feats
    assert view.shape[-1] == len(E.VIEW_DIMS) == 35 and np.isfinite(view).all()


# ----------------------------------------------------------------------------------------------------------
# Geometric features checked by hand on a graph of eight viewpoints (heading clockwise from +y, z up)
#
#   v0 at the origin; navigable from it: v1 (heading 10, 2.2 m, level), v2 (heading 100, 1 m, 0.3 m up,
#   a dead end), v3 (heading 200, 4 m, 0.8 m down); visible only: v4 (heading 35, 9 m, 1 m up), v5
#   (heading 300, 5 m, 0.3 m down); v6 beyond v1 and v7 beyond v3 (neither visible from v0).


def polar(h, dxy, z, origin=(0.0, 0.0)):
    r = math.radians(h)
    return [origin[0] + dxy * math.sin(r), origin[1] + dxy * math.cos(r), z]


def feature_graph():
    pos = np.array([[0, 0, 0], polar(10, 2.2, 0), polar(100, 1, 0.3), polar(200, 4, -0.8), polar(35, 9, 1.0),
                    polar(300, 5, -0.3), polar(10, 5.2, 0), polar(200, 7, -0.8)])
    adj = np.zeros((8, 8), bool)
    for i, j in ((0, 1), (0, 2), (0, 3), (1, 6), (3, 7)):
        adj[i, j] = adj[j, i] = True
    vis = adj.copy()
    vis[0, [4, 5]] = vis[[4, 5], 0] = True
    vis[1, 6] = vis[6, 1] = True
    return pos, adj, vis


def test_geometric_feature_blocks_by_hand():
    """Planted bugs caught: headings not relative to the view; sectors or distance bins shifted; counts
    or caps wrong; the forward target's block of another neighbour; elevation one-hot reversed."""
    pos, adj, vis = feature_graph()
    f = E.geometry_features(pos, adj, vis)
    assert f.shape == (8, 36, 128) and f.dtype == np.float32
    d = {j: float(np.linalg.norm(pos[j])) for j in range(1, 6)}  # 2.2, 1.044, 4.079, 9.055, 5.009 m from v0

    def want(view, blocks):
        got = f[0, view]
        for (lo, hi), values in blocks.items():
            w = np.zeros(hi - lo)
            for k, v in values.items():
                w[k - lo] = v
            np.testing.assert_allclose(got[lo:hi], w, rtol=0, atol=1e-6, err_msg="view %d, dims %d-%d" % (view, lo, hi - 1))

    # view 12: heading 0, level. Sectors of 45 degrees: v1 (10) 0, v4 (35) 1, v2 (100) 2, v3 (-160) 4, v5 (-60) 7
    want(12, {
        (0, 24): {0 * 3 + 1: 1 / 2, 2 * 3 + 0: 1 / 2, 4 * 3 + 2: 1 / 2},  # v1 < 3 m, v2 < 1.5 m, v3 >= 3 m
        (24, 32): {24: 1, 25: 2.2 / 5, 26: (10 / 40 + 1) / 2, 27: 0.5, 28: 0.5, 29: 1 / 4, 30: 2 / 8, 31: 2 / 40},
        (32, 64): {32 + 0 * 4 + 1: 1 / 4, 32 + 2 * 4 + 0: 1 / 4, 32 + 4 * 4 + 2: 1 / 4, 32 + 1 * 4 + 3: 1 / 4,
                   32 + 7 * 4 + 2: 1 / 4},  # v1 < 4, v2 < 2, v3 < 8, v4 >= 8, v5 < 8 m
        (64, 72): {64: d[1] / 15, 65: d[4] / 15, 66: d[2] / 15, 68: d[3] / 15, 71: d[5] / 15},
        # ahead (|heading| < 90): navigable v1 (height step 0: bin [0, 0.5)); visible v1, v4 (+1), v5 (-0.3)
        (72, 80): {72 + 2: 1 / 3, 76 + 2: 1 / 3, 76 + 3: 1 / 3, 76 + 1: 1 / 3},
        (80, 84): {81: 1, 83: 0.8 / 10},  # level; v0 is 0.8 m above the lowest viewpoint
        # frustum (40 degrees either side): v1 in column 2 (< 3 m, navigable), v4 in column 3 (>= 6 m, visible)
        (84, 108): {84 + 2 * 3 + 0: 1 / 2, 96 + 3 * 3 + 2: 1 / 2},
        (108, 116): {108: 1 - 2.2 / 5, 110: 1 - d[2] / 5, 112: 1 - d[3] / 5},
        (116, 124): {116: 2 / 8, 118: 1 / 8, 120: 2 / 8},
        (124, 128): {124: 3 / 8, 125: 5 / 40, 126: 5 / 7, 127: 0},
    })
    # view 15: heading 90. v2 10 off (sector 0), v1 -80 (sector 6), v3 110 (sector 2); forward: v2, a dead end
    want(15, {
        (0, 24): {0 * 3 + 0: 1 / 2, 6 * 3 + 1: 1 / 2, 2 * 3 + 2: 1 / 2},
        (24, 32): {24: 1, 25: d[2] / 5, 26: (10 / 40 + 1) / 2, 27: math.atan2(0.3, 1) / math.pi + 0.5,
                   28: 0.3 / 2 + 0.5, 29: 1 / 4, 30: 1 / 8, 31: 1 / 40},
        (80, 84): {81: 1, 83: 0.08},
        (124, 128): {124: 3 / 8, 125: 5 / 40, 126: 5 / 7, 127: 1},
    })
    # view 24: heading 0, camera up: the same forward target, 30 degrees below the camera's centre
    want(24, {(24, 32): {24: 1, 25: 2.2 / 5, 26: 0.625, 27: -1 / 6 + 0.5, 28: 0.5, 29: 1 / 4, 30: 2 / 8, 31: 2 / 40},
              (80, 84): {82: 1, 83: 0.08}})
    want(0, {(80, 84): {80: 1, 83: 0.08}})  # heading 0, camera down
    # view 18: heading 180: nothing within 40 degrees but v3 (20 off, navigable): forward to v3
    assert f[0, 18, 24] == 1 and f[0, 18, 25] == pytest.approx(min(d[3] / 5, 1))
    assert f[0, 18, 26] == pytest.approx((20 / 40 + 1) / 2)
    assert f[4].sum() > 0 and (f[4, :, 0:32] == 0).all()  # v4 has no neighbour: no navigable, no forward target


def _tsv_line(scan, vp, x):
    return "\t".join([scan, vp, "640", "480", "60", base64.b64encode(x.astype(np.float32).tobytes()).decode()]) + "\n"


def test_resnet_tsv(synth_dir, tmp_path):
    w, _, _ = synth_world(synth_dir, features="none")
    rng = np.random.default_rng(0)
    x = rng.standard_normal((len(w.vp_ids), 36, 5)).astype(np.float32)
    lines = [_tsv_line(w.scans[w.scan_of[g]], v, x[g]) for g, v in enumerate(w.vp_ids)]
    lines.insert(3, _tsv_line("otherScan", "zz", x[0]))  # viewpoints of scans not loaded are skipped
    good = tmp_path / "feats.tsv"
    good.write_text("".join(lines))
    w2, _, _ = synth_world(synth_dir, features="resnet:%s" % good)
    assert w2.feature_dim == 5
    np.testing.assert_array_equal(w2.feats, x)

    def bad(text, match):
        p = tmp_path / "bad.tsv"
        p.write_text(text)
        with pytest.raises(E.DataError, match=match):
            synth_world(synth_dir, features="resnet:%s" % p)

    bad("".join(lines[:5]) + "scan\tvp\t640\n" + "".join(lines[5:]), r"bad.tsv:6: expected 6")
    bad("".join(lines[:2]) + "\t".join(lines[2].split("\t")[:5] + ["@@not base64@@\n"]) + "".join(lines[3:]),
        r"bad.tsv:3: features are not base64")
    bad("\t".join(lines[0].split("\t")[:5] + ["\n"]), r"bad.tsv:1: 0 floats is not 36 views")
    bad(lines[0] + _tsv_line(conftest.SCAN_A, "a1", x[1, :, :4]), r"bad.tsv:2: feature dimension 4, earlier lines 5")
    bad(lines[0] + "\t".join(lines[1].split("\t")[:5] + [base64.b64encode(b"\0" * 4 * 35).decode() + "\n"]),
        r"bad.tsv:2: 35 floats is not 36 views")
    bad("".join(lines[:-1]), r"no features for viewpoint b2 of scan synthB \(1 missing\)")
    with pytest.raises(E.DataError, match="no ResNet feature file"):
        synth_world(synth_dir, features="resnet:%s" % (tmp_path / "nowhere.tsv"))
    with pytest.raises(E.DataError, match="unknown features"):
        synth_world(synth_dir, features="clip")


# ----------------------------------------------------------------------------------------------------------
# Tokenizer, vocabulary, encoding


def test_tokenizer_as_the_original():
    assert E.tokenize("Walk past the table... Turn LEFT!? Stop.") == \
        ["walk", "past", "the", "table", "...", "turn", "left", "!", "?", "stop", "."]
    assert E.tokenize("go up-stairs, then wait") == ["go", "up", "-", "stairs", ",", "then", "wait"]
    assert E.tokenize("  stop. , there ") == ["stop", ". ,", "there"]  # the original keeps a spaced run whole
    assert E.tokenize("bedroom_2") == ["bedroom_2"]


def test_vocabulary_and_encoding():
    tasks = [{"instructions": ["turn left . turn right .", "turn left and stop ."] * 3}]
    vocab = E.build_vocab(tasks, min_count=5)
    assert vocab[:3] == ["<PAD>", "<UNK>", "<EOS>"] and E.PAD == 0 and E.UNK == 1 and E.EOS == 2
    assert vocab[3:] == ["turn", ".", "left"]  # by count (9, 9, 6; ties in order of appearance); 3 is too few
    w2i = {w: i for i, w in enumerate(vocab)}
    assert E.encode("Turn left, stop.", w2i) == [w2i["."], E.UNK, E.UNK, w2i["left"], w2i["turn"], E.EOS]  # reversed
    long = " ".join("w%d" % k for k in range(100))
    w2i.update({"w%d" % k: 10 + k for k in range(100)})
    ids = E.encode(long, w2i)
    assert len(ids) == E.MAX_INSTR_LEN == 80 and ids[-1] == E.EOS
    assert ids[:-1] == [10 + k for k in range(99, 20, -1)]  # the instruction's last 79 words, reversed


def test_real_vocabulary(real_vocab):
    assert real_vocab[:3] == ["<PAD>", "<UNK>", "<EOS>"] and len(real_vocab) == 990
    assert " " not in real_vocab and ".." in real_vocab  # runs of full stops are kept whole, as the original


# ----------------------------------------------------------------------------------------------------------
# Metrics


def grid_dist(a, b):
    """Shortest distance on a unit grid graph; node k is (k // 3, k % 3), as networkx.grid_graph([3, 4])."""
    a, b = np.asarray(a), np.asarray(b)
    return (np.abs(a // 3 - b // 3) + np.abs(a % 3 - b % 3)).astype(float)


def node(i, j):
    return 3 * i + j


def test_ndtw_reference_doctest():
    pred = [node(0, 0), node(1, 0), node(2, 0), node(3, 0)]
    ref = [node(0, 0), node(1, 0), node(2, 1), node(3, 2)]
    d = grid_dist(np.repeat(pred, 4), np.tile(ref, 4)).reshape(4, 4)
    assert E.dtw(d) == 3.0
    m = E.path_metrics(pred, ref, grid_dist)
    assert m["nDTW"] == pytest.approx(0.7788007831, abs=1e-10)
    assert m["TL"] == 3.0 and m["NE"] == 2.0 and m["SR"] == 1.0 and m["SDTW"] == m["nDTW"]
    pc = np.mean(np.exp(-np.array([0, 0, 1, 2]) / 3))  # coverage: each reference node's nearest prediction
    expected = pc * 5  # reference length 1 + 2 + 2
    assert m["CLS"] == pytest.approx(pc * expected / (expected + abs(expected - 3)))


def test_spl_cls_and_success_by_hand(synth_dir):
    w, _, _ = synth_world(synth_dir)
    g = {v: gi(w, v) for v in ("a0", "a1", "a2", "a3", "a7")}
    # a detour a0 -> a1 -> a0 -> a2 on the way to a2: TL 6, shortest 2
    m = E.path_metrics([g["a0"], g["a1"], g["a0"], g["a2"]], [g["a0"], g["a2"]], w.distance)
    assert m["TL"] == pytest.approx(6) and m["NE"] == 0 and m["SR"] == m["OSR"] == 1
    assert m["SPL"] == pytest.approx(2 / 6) and m["CLS"] == pytest.approx(1 / 3)
    assert m["nDTW"] == pytest.approx(math.exp(-2 / (2 * 3)))  # DTW 2: a1 is 2 from a0
    # passing near the goal but stopping far: OSR without SR
    m = E.path_metrics([g["a7"], g["a3"], g["a0"], g["a3"]], [g["a7"], g["a3"], g["a0"], g["a1"]], w.distance)
    assert m["SR"] == 0 and m["OSR"] == 1 and m["SPL"] == 0 and m["NE"] == pytest.approx(5)
    # turns in place repeat the viewpoint; they add nothing
    a = E.path_metrics([g["a0"], g["a0"], g["a2"], g["a2"]], [g["a0"], g["a2"]], w.distance)
    assert a == E.path_metrics([g["a0"], g["a2"]], [g["a0"], g["a2"]], w.distance)
    assert a["SPL"] == a["nDTW"] == a["CLS"] == 1.0


def test_success_is_strict():
    m = E.path_metrics([node(0, 0)], [node(0, 0), node(3, 0)], grid_dist)  # stops exactly 3 m away
    assert m["NE"] == 3.0 and m["SR"] == 0.0 and m["OSR"] == 0.0
    m = E.path_metrics([node(0, 0), node(1, 0)], [node(0, 0), node(3, 0)], grid_dist)
    # SR * shortest / max(TL, shortest): a success that stops short of a 3 m goal after 1 m scores SPL 1
    assert m["NE"] == 2.0 and m["SR"] == 1.0 and m["SPL"] == 1.0


def test_dtw_by_hand():
    """Planted bugs caught: the horizontal move left out or taken from two columns back; the recursion
    starting at row or column 0; the start cell moved."""
    assert E.dtw(np.array([[1.0, 2.0, 3.0]])) == 6.0  # one predicted point against three: every cell
    assert E.dtw(np.array([[1.0, 2.0, 3.0], [4.0, 1.0, 1.0]])) == 3.0  # (0,0) (1,1) (1,2): 1 + 1 + 1
    assert E.dtw(np.array([[9.0, 0.0], [0.0, 9.0]])) == 18.0  # both corners are forced


def test_score_and_path_metrics_by_hand(synth):
    """Planted bugs caught: the oracle error measured to another viewpoint than the goal; turns in place
    not removed for nDTW; SPL and CLS wrong on paths of at most 1 m; the per-episode list without
    instr_id; a two-viewpoint path refused."""
    d, world, eps, vocab = synth
    g = {v: world.vp(conftest.SCAN_A, v) for v in ("a0", "a1", "a2", "a3", "a7")}
    m = E.path_metrics([g["a7"], g["a3"], g["a7"]], [g["a7"], g["a3"], g["a0"], g["a1"]], world.distance)
    assert m["OSR"] == 0.0 and m["NE"] == pytest.approx(7.0)  # a3 is on the path, but 5 m from the goal a1
    turned = E.path_metrics([g["a0"], g["a1"], g["a1"], g["a2"]], [g["a0"], g["a2"]], world.distance)
    assert turned == E.path_metrics([g["a0"], g["a1"], g["a2"]], [g["a0"], g["a2"]], world.distance)
    line = lambda a, b: np.abs(np.asarray(a) - np.asarray(b)) * 0.5  # noqa: E731  (points 0.5 m apart)
    m = E.path_metrics([0, 1, 2], [0, 1], line)  # TL 1 m, shortest 0.5 m, success
    assert m["SR"] == 1.0 and m["SPL"] == pytest.approx(0.5) and m["CLS"] == pytest.approx(0.5 * 1.0)
    env = E.R2RBatch(world, eps["train"], len(eps["train"]))
    results = r2r_tools.run_agent(env, "stop", np.arange(len(eps["train"])))
    assert min(len(p) for p in eps["train"].paths) == 2  # train holds a path of two viewpoints
    means, per = E.score(world, eps["train"], results)
    assert [x["instr_id"] for x in per] == [r["instr_id"] for r in results]
    assert means["SR"] == pytest.approx(3 / 12)  # stopping at once succeeds on a0 -> a2 (2 m) only


def test_score_rejects_bad_results(synth_dir):
    w, ep, _ = synth_world(synth_dir)
    env = E.R2RBatch(w, ep, batch_size=4)
    res = r2r_tools.run_agent(env, "stop", np.arange(len(ep)))
    m, per = E.score(w, ep, res)
    assert len(per) == len(ep) and m["TL"] == 0 and m["SR"] == 0

    def bad(results, match):
        with pytest.raises(E.DataError, match=match):
            E.score(w, ep, results)

    bad(res + [{"instr_id": "99_0", "trajectory": [["a0", 0, 0]]}], "unknown instruction id '99_0'")
    bad(res + [{"instr_id": ["11_0"], "trajectory": [["a0", 0, 0]]}], "unknown instruction id")
    bad(res + ["11_0"], "unknown instruction id None")
    bad(res + [res[4]], "'12_1' appears twice")
    bad(res[1:], "1 instruction ids of the split are missing, e.g. 11_0")
    bad([], "9 instruction ids")
    jump = [dict(r) for r in res]
    jump[0] = {"instr_id": "11_0", "trajectory": [["a0", 0, 0], ["a5", 0, 0], ["a0", 0, 0], ["a6", 0, 0]]}
    bad(jump, "results 11_0: step 3 jumps from a0 to a6, which is no edge")
    jump[0] = {"instr_id": "11_0", "trajectory": [["a1", 0, 0], ["a0", 0, 0]]}
    bad(jump, "11_0: the trajectory must start")
    jump[0] = {"instr_id": "11_0", "trajectory": [["a0", 0, 0], ["b1", 0, 0]]}
    bad(jump, "viewpoint 'b1' is not in scan 'synthA'")
    jump[0] = {"instr_id": "11_0", "trajectory": []}
    bad(jump, "must start")
    for t in (5, [5], None, [[["a0"]]]):
        jump[0] = {"instr_id": "11_0", "trajectory": t}
        with pytest.raises(E.DataError):
            E.score(w, ep, jump)
    jump[0] = {"instr_id": "11_0"}
    bad(jump, "not a list")
    tw, tep, _ = synth_world(synth_dir, "test")
    tres = r2r_tools.run_agent(E.R2RBatch(tw, tep), "random", np.arange(len(tep)))
    with pytest.raises(E.DataError, match="no goals"):
        E.score(tw, tep, tres)


def test_load_errors(synth_dir, tmp_path):
    with pytest.raises(E.DataError, match="unknown split 'val'"):
        E.load(synth_dir, "val")
    with pytest.raises(E.DataError, match="no R2R data in"):
        E.load(str(tmp_path / "nowhere"), "val_seen")
    with open(os.path.join(synth_dir, "R2R_val_unseen.json"), "w") as f:
        json.dump([{"scan": "noSuchScan", "path_id": 1, "path": ["x", "y"], "heading": 0, "instructions": ["a"]}], f)
    with pytest.raises(E.DataError, match="unknown scan 'noSuchScan'"):
        E.load(synth_dir, "val_unseen")
    with open(os.path.join(synth_dir, "R2R_val_unseen.json"), "w") as f:
        f.write('[{"scan": "synthA"')
    with pytest.raises(E.DataError, match="R2R_val_unseen.json is not valid JSON"):
        E.load(synth_dir, "val_unseen")
    with open(os.path.join(synth_dir, "R2R_val_unseen.json"), "w") as f:
        json.dump([{"scan": "synthA", "path": ["a0"]}], f)
    with pytest.raises(E.DataError, match="item 0 is not an R2R task"):
        E.load(synth_dir, "val_unseen")
    with open(os.path.join(synth_dir, "R2R_val_unseen.json"), "w") as f:
        json.dump([{"scan": "synthA", "path_id": 1, "path": ["a0", "q"], "heading": 0, "instructions": ["a"]}], f)
    with pytest.raises(E.DataError, match="task 1: viewpoint 'q' is not in scan 'synthA'"):
        E.load(synth_dir, "val_unseen")
    with open(os.path.join(synth_dir, "connectivity", "synthB_connectivity.json"), "w") as f:
        json.dump([{"image_id": "b0"}], f)
    with pytest.raises(E.DataError, match="synthB_connectivity.json is not a connectivity graph"):
        E.load(synth_dir, "val_seen")


# ----------------------------------------------------------------------------------------------------------
# Real data: the official evaluator, reference figures, baselines, teacher


@pytest.fixture(scope="session")
def real_vocab(real_dir):
    return E.build_vocab(E.load_tasks(real_dir, "train"))


@pytest.fixture(scope="session")
def real_world(real_dir):
    """One world over the scans of train, val_seen and val_unseen (72 scans), without features."""
    scans = {t["scan"] for t in E.load_tasks(real_dir, "train,val_seen,val_unseen")}
    return E.World(real_dir, scans, features="none")


@functools.lru_cache(maxsize=None)
def _real_episodes(world, split, vocab_key):
    return E.Episodes(world, E.load_tasks(world.data_dir, split), list(vocab_key))


@pytest.fixture(scope="session")
def real_episodes(real_world, real_vocab):
    return lambda split: _real_episodes(real_world, split, tuple(real_vocab))


@functools.lru_cache(maxsize=None)
def _run(world, episodes, agent):
    env = E.R2RBatch(world, episodes, 100, seed=0, max_steps=30 if agent == "random" else 20)
    return r2r_tools.run_agent(env, agent, np.arange(len(episodes)), seed=0)


class OfficialEvaluator:
    """tasks/R2R/eval.py of the Matterport3D simulator, written again from the raw files: a graph of the
    included viewpoints with unobstructed edges weighted by the Euclidean distance of pose[3], pose[7],
    pose[11]; shortest distances by Dijkstra; NE from the final position, the oracle error from the position
    of the path nearest the goal, TL summed over consecutive viewpoints, SR and OSR as error < 3 m, and
    SPL = SR * shortest / max(TL, shortest, 0.01). It is a copy of the official evaluator's logic, an independent
    check of env_r2r.score (an oracle, not a second implementation of ours): it shares no code with env_r2r."""

    def __init__(self, data_dir, split):
        with open(os.path.join(data_dir, "R2R_%s.json" % split)) as f:
            self.gt = {item["path_id"]: item for item in json.load(f)}
        self.data_dir, self.graphs, self.dist = data_dir, {}, {}
        self.instr_ids = {"%s_%d" % (k, i) for k, item in self.gt.items() for i in range(len(item["instructions"]))}

    def graph(self, scan):
        if scan not in self.graphs:
            with open(os.path.join(self.data_dir, "connectivity", "%s_connectivity.json" % scan)) as f:
                data = json.load(f)
            g = {}
            for i, item in enumerate(data):
                if item["included"]:
                    for j, conn in enumerate(item["unobstructed"]):
                        if conn and data[j]["included"]:
                            assert data[j]["unobstructed"][i], "Graph should be undirected"
                            p, q = item["pose"], data[j]["pose"]
                            d = ((p[3] - q[3]) ** 2 + (p[7] - q[7]) ** 2 + (p[11] - q[11]) ** 2) ** 0.5
                            g.setdefault(item["image_id"], {})[data[j]["image_id"]] = d
                            g.setdefault(data[j]["image_id"], {})[item["image_id"]] = d
            self.graphs[scan] = g
        return self.graphs[scan]

    def distance(self, scan, a, b):
        if (scan, a) not in self.dist:
            g, dist, heap = self.graph(scan), {a: 0.0}, [(0.0, a)]
            while heap:
                d, u = heapq.heappop(heap)
                if d > dist[u]:
                    continue
                for v, wt in g.get(u, {}).items():
                    if d + wt < dist.get(v, math.inf):
                        dist[v] = d + wt
                        heapq.heappush(heap, (d + wt, v))
            self.dist[(scan, a)] = dist
        return self.dist[(scan, a)][b]

    def score_item(self, instr_id, path):
        gt = self.gt[int(instr_id.split("_")[0])]
        scan, start, goal = gt["scan"], gt["path"][0], gt["path"][-1]
        assert start == path[0][0], "Result trajectories should include the start position"
        ne = self.distance(scan, path[-1][0], goal)
        oracle = min(self.distance(scan, p[0], goal) for p in path)
        tl = 0.0
        for prev, curr in zip(path[:-1], path[1:]):
            if prev[0] != curr[0]:
                assert curr[0] in self.graph(scan)[prev[0]], "no edge"
            tl += self.distance(scan, prev[0], curr[0])
        sp = self.distance(scan, start, goal)
        sr = float(ne < 3.0)
        return {"TL": tl, "NE": ne, "SR": sr, "OSR": float(oracle < 3.0), "SPL": sr * sp / max(tl, sp, 0.01)}

    def score(self, results):
        per = {r["instr_id"]: self.score_item(r["instr_id"], r["trajectory"]) for r in results}
        assert set(per) == self.instr_ids
        return {k: float(np.mean([m[k] for m in per.values()])) for k in ("TL", "NE", "SR", "OSR", "SPL")}, per


@pytest.mark.parametrize("agent", ["random", "teacher"])
def test_score_agrees_with_the_official_evaluator(agent, real_dir, real_world, real_episodes):
    ep = real_episodes("val_unseen")
    results = json.loads(json.dumps(_run(real_world, ep, agent)))  # as read back from a results file
    means, per = E.score(real_world, ep, results)
    off_means, off_per = OfficialEvaluator(real_dir, "val_unseen").score(results)
    for k in off_means:
        assert means[k] == pytest.approx(off_means[k], abs=1e-6), k
    for m in per:
        for k in off_means:
            assert m[k] == pytest.approx(off_per[m["instr_id"]][k], abs=1e-6), (m["instr_id"], k)
    assert means["SPL"] <= means["SR"] <= means["OSR"]
    assert 0.1 < means["SR"] < 1  # a real spread of outcomes, not a trivial agreement


def test_shortest_agent_reaches_every_goal(real_world, real_episodes):
    m, _ = E.score(real_world, real_episodes("val_unseen"), _run(real_world, real_episodes("val_unseen"), "shortest"))
    assert m["SR"] == 1.0 and m["NE"] == 0.0 and m["OSR"] == 1.0 and m["SPL"] == pytest.approx(1.0)
    assert m["TL"] == pytest.approx(9.48, abs=0.005)  # the annotated paths are 9.50 m; a few are not shortest


def test_stop_agent_reference_ne(real_world, real_episodes):
    m, _ = E.score(real_world, real_episodes("val_unseen"), _run(real_world, real_episodes("val_unseen"), "stop"))
    assert m["NE"] == pytest.approx(9.48, abs=0.005) and m["SR"] == 0.0 and m["TL"] == 0.0


def test_random_agent_matches_the_paper(real_world, real_episodes):
    m, _ = E.score(real_world, real_episodes("val_unseen"), _run(real_world, real_episodes("val_unseen"), "random"))
    assert m["SR"] == pytest.approx(381 / 2349, abs=1e-9)  # measured, seed 0: 16.2 %
    assert abs(m["SR"] - 0.163) < 0.01 and abs(m["NE"] - 9.23) < 0.2  # the paper's Random row


def test_real_shortest_paths_scipy_and_fallback_agree(real_dir):
    pytest.importorskip("scipy")
    for scan in ("17DRP5sb8fy", "8194nk5LbLH"):
        _, pos, adj, _ = E.read_connectivity(real_dir, scan)
        _same_paths(E.shortest_paths(_weights(pos, adj)), E.shortest_paths(_weights(pos, adj), use_scipy=False))


# ----------------------------------------------------------------------------------------------------------
# README's claim that needs the data: shortest paths on all 90 scans


def test_scipy_and_numpy_shortest_paths_agree_on_all_90_scans(real_dir):
    """README: SciPy's Dijkstra and the NumPy Floyd-Warshall fallback agree on next hops and distances for
    all 90 scans (about 2 s)."""
    pytest.importorskip("scipy")
    scans = r2r_tools.all_scans(real_dir)
    assert len(scans) == 90
    for scan in scans:
        _, pos, adj, _ = E.read_connectivity(real_dir, scan)
        w = np.where(adj, np.linalg.norm(pos[:, None] - pos[None], axis=-1), np.inf)
        (d1, x1), (d2, x2) = E.shortest_paths(w), E.shortest_paths(w, use_scipy=False)
        assert np.array_equal(np.isfinite(d1), np.isfinite(d2)), scan
        np.testing.assert_allclose(d1[np.isfinite(d1)], d2[np.isfinite(d2)], rtol=0, atol=1e-9, err_msg=scan)
        assert np.array_equal(x1, x2), scan


def test_real_data_counts(real_dir, real_world, real_episodes):
    assert len(r2r_tools.all_scans(real_dir)) == 90
    assert [len(real_episodes(s)) for s in ("train", "val_seen", "val_unseen")] == [14039, 1021, 2349]
    assert len(real_world.scans) == 72


# ----------------------------------------------------------------------------------------------------------
# The vectorised simulator against its definitions: the step is one gather in World.transition and the teacher
# one in World.teacher_by_hop; r2r_tools.teacher_action is the teacher's plain form, and the transitions are
# checked against the rules of the actions (docs/simulator.md) at every state of the 72 scans.


def obs_by_definition(world, episodes, idx, vp, view, ended):
    """An observation from its definition, at given viewpoints, views and ends: the teacher by
    r2r_tools.teacher_action (its plain form, not World's table), the distance by World.distance."""
    goal, n = episodes.goal[idx], episodes.instr_len[idx]
    return {"feature": world.feats[vp, view],
            "teacher": np.where(ended, E.STOP, r2r_tools.teacher_action(world, vp, view, goal)),
            "can_forward": world.fwd[vp, view] >= 0, "ended": ended,
            "distance": world.distance(vp, goal),
            "instr": episodes.instr[idx][:, : n.max()], "instr_len": n, "view": view, "vp": vp}


def assert_same_obs(got, want, where):
    assert sorted(got) == sorted(want), where
    for k in want:
        assert got[k].dtype == want[k].dtype and got[k].shape == want[k].shape, (where, k)
        assert np.array_equal(got[k], want[k]), (where, k)


def _same_rollouts(world, episodes, seed, batch=100, max_steps=40):
    """Random batches of episodes under random action sequences, half teacher actions and half uniform
    over the six (stop rarer, so that episodes run long). After every step: a live agent is in the state that
    World.transition gives for its action, an ended one where it was; an episode ends at stop or max_steps;
    the observation is obs_by_definition's; the trajectories are the poses of the live steps. Returns how many steps
    moved to another viewpoint."""
    rng = np.random.default_rng(seed)
    env, V = E.R2RBatch(world, episodes, batch, max_steps=max_steps), E.N_VIEWS
    pose = lambda o, b: [world.vp_ids[o["vp"][b]], float((o["view"][b] % 12) * E.HEADING_STEP),  # noqa: E731
                         float((o["view"][b] // 12 - 1) * E.HEADING_STEP)]
    moves = 0
    for k in range(3):
        idx = rng.choice(len(episodes), batch, replace=False)
        obs = env.reset(idx)
        view0 = np.round(episodes.heading[idx] / E.HEADING_STEP).astype(np.int64) % 12 + 12  # level, the task's heading
        assert np.array_equal(obs["vp"], episodes.start[idx]) and np.array_equal(obs["view"], view0)
        assert_same_obs(obs, obs_by_definition(world, episodes, idx, obs["vp"], obs["view"], np.zeros(batch, bool)), (k, 0))
        trajs = [[pose(obs, b)] for b in range(batch)]
        t = 0
        while not obs["ended"].all():
            a = np.where(rng.random(batch) < 0.5, obs["teacher"],
                         rng.choice(E.N_ACTIONS, batch, p=[0.24, 0.24, 0.12, 0.12, 0.26, 0.02]))
            prev, obs, t = obs, env.step(a), t + 1
            live, s = ~prev["ended"], prev["vp"] * V + prev["view"]
            np.testing.assert_array_equal(obs["vp"] * V + obs["view"], np.where(live, world.transition[s, a], s))
            np.testing.assert_array_equal(obs["ended"], prev["ended"] | (a == E.STOP) | (t >= max_steps))
            assert_same_obs(obs, obs_by_definition(world, episodes, idx, obs["vp"], obs["view"], obs["ended"]), (k, t))
            assert env.t == t
            for b in np.flatnonzero(live):
                trajs[b].append(pose(obs, b))
            moves += int((obs["vp"] != prev["vp"]).sum())
        assert env.trajectories() == [{"instr_id": episodes.instr_ids[e], "trajectory": tr} for e, tr in zip(idx, trajs)]
    return moves


def test_vectorised_simulator_matches_the_reference(real_dir, real_world, real_episodes, real_vocab):
    """Planted bugs caught: ended episodes still moving; the teacher table's rows shifted by one edge. (The
    reference was once a second copy of the step, commit 1de99a5's batched logic; it is now the definitions
    above.)"""
    # real geometric features on four small val_unseen scans: every feature row looked up must match
    scans = ["8194nk5LbLH", "EU6Fwq7SyZv", "Z6MFQCViBuw", "x8F5xyUWy9e"]
    geo = E.World(real_dir, scans)
    tasks = [t for t in E.load_tasks(real_dir, "val_unseen") if t["scan"] in scans]
    assert _same_rollouts(geo, E.Episodes(geo, tasks, real_vocab), seed=0) == 1519  # of 7,323 agent steps
    # every scan of train, val_seen and val_unseen (no features): moves, teacher, distances, trajectories
    for seed, split in enumerate(("train", "val_seen", "val_unseen")):
        assert _same_rollouts(real_world, real_episodes(split), seed=seed + 1) > 1000


def test_teacher_and_transition_tables_match_the_reference_everywhere(real_world):
    """The teacher's table against teacher_action (its plain form) at 200,000 random states; the distances
    against Bellman's equation over the next hops; every (state, action) transition of the 72 scans against
    the rules of the actions. Planted bugs caught: tilting up wrapping round to the bottom instead of
    stopping at +30 degrees; the teacher table's rows shifted by one edge."""
    # agents placed at random states toward random goals of their scan, all goals reachable
    w, rng, n = real_world, np.random.default_rng(0), 200_000
    vp = rng.integers(len(w.vp_ids), size=n)
    goal = w.off[w.scan_of[vp]] + rng.integers(w.n_of[w.scan_of[vp]])
    goal[::50] = vp[::50]  # some at the goal
    view = rng.integers(E.N_VIEWS, size=n)
    hop = w.next_hop(vp, goal)
    reach = (hop >= 0) | (vp == goal)
    assert 0.99 < reach.mean() < 1  # real scans have a few viewpoints apart from the rest
    want = r2r_tools.teacher_action(w, vp, view, goal)  # the definition
    got = w.teacher(vp, view, goal)  # the table
    assert got.dtype == want.dtype == np.int64
    np.testing.assert_array_equal(got, want)
    assert (got[~reach] == E.STOP).all() and (got[vp == goal] == E.STOP).all()  # no path, or there: stop
    # d(vp, goal) = |pos[hop] - pos[vp]| + d(hop, goal) on the way; 0 at the goal; inf without a path
    d, on = w.distance(vp, goal), reach & (vp != goal)
    np.testing.assert_allclose(d[on], np.linalg.norm(w.pos[hop[on]] - w.pos[vp[on]], axis=1) + w.distance(hop[on], goal[on]))
    assert (d[vp == goal] == 0).all() and not np.isfinite(d[~reach]).any()
    # every (state, action) transition: turns by one of 12 headings, tilts within the 3 levels (at the limit:
    # no move), forward to navigable location 1 keeping the view (none: no move), stop stays
    s = np.arange(len(w.vp_ids) * E.N_VIEWS)
    g, v = np.divmod(s, E.N_VIEWS)
    heading, level, T = v % 12, v // 12, w.transition
    state = lambda g_, heading_, level_: g_ * E.N_VIEWS + heading_ + 12 * level_  # noqa: E731
    np.testing.assert_array_equal(T[:, E.LEFT], state(g, (heading + 11) % 12, level))
    np.testing.assert_array_equal(T[:, E.RIGHT], state(g, (heading + 1) % 12, level))
    np.testing.assert_array_equal(T[:, E.UP], np.where(level == 2, s, state(g, heading, level + 1)))
    np.testing.assert_array_equal(T[:, E.DOWN], np.where(level == 0, s, state(g, heading, level - 1)))
    f = w.fwd[g, v]
    np.testing.assert_array_equal(T[:, E.FORWARD], np.where(f >= 0, f * E.N_VIEWS + v, s))
    np.testing.assert_array_equal(T[:, E.STOP], s)


def simulator_doc():
    with open(SIMULATOR_DOC) as f:
        return f.read()


def doc_table(first):
    """Rows of the docs/simulator.md table whose header's first cell is `first`: {first cells: cells}."""
    rows, on = {}, False
    for line in simulator_doc().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and cells[0] == first:
            on = True
        elif on and line.startswith("|"):
            if not set(cells[0]) <= set("-: "):
                rows[" ".join(cells[:2]) if first == "agent" else cells[0]] = cells
        elif on:
            break
    return rows


def pct(cell):
    return float(cell.replace("%", "").strip())


def test_teacher_statistics_match_the_simulator_doc(real_world, real_episodes):
    rows = doc_table("teacher on")
    assert set(rows) == {"train", "val_seen", "val_unseen"}
    for split, cells in rows.items():
        st = r2r_tools.teacher_stats(real_world, real_episodes(split))
        got = [st["episodes"], round(100 * st["reach_20"], 1), round(100 * st["reach_any"], 1),
               round(st["mean_actions"], 1), round(100 * st["SR_20"], 1), round(100 * st["forward_off_path"], 1)]
        want = [int(cells[1].replace(",", ""))] + [pct(c) for c in cells[2:7]]
        assert got == want, split


def test_baselines_match_the_simulator_doc(real_world, real_episodes):
    rows = doc_table("agent")
    assert set(rows) == {"%s %s" % (a, s) for a in ("shortest", "random", "stop") for s in ("val_seen", "val_unseen")}
    for key, cells in rows.items():
        agent, split = key.split()
        m, _ = E.score(real_world, real_episodes(split), _run(real_world, real_episodes(split), agent))
        got = [round(m["TL"], 2), round(m["NE"], 2), round(100 * m["SR"], 1), round(100 * m["OSR"], 1),
               round(100 * m["SPL"], 1), round(100 * m["nDTW"], 1)]
        assert got == [float(c.replace("%", "")) for c in cells[2:8]], key


# ----------------------------------------------------------------------------------------------------------
# Download, against a local server


class _Quiet(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


@pytest.fixture
def serve():
    servers = []

    def start(directory):
        srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(_Quiet, directory=str(directory)))
        threading.Thread(target=srv.serve_forever, daemon=True).start()
        servers.append(srv)
        return "http://127.0.0.1:%d" % srv.server_address[1]

    yield start
    for srv in servers:
        srv.shutdown()
        srv.server_close()


def _download(url, dest):
    return subprocess.run(conftest.command("support.r2r_tools", "download", "--dest", dest, "--r2r-base", url,
                                           "--connectivity-base", url + "/connectivity"),
                          capture_output=True, text=True, timeout=120, cwd=ROOT)


def _files(root):
    return sorted(os.path.relpath(os.path.join(d, f), root) for d, _, fs in os.walk(root) for f in fs)


def _sha(path):
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def test_download_from_a_local_server(real_dir, serve, tmp_path):
    url = serve(real_dir)
    sandbox = tmp_path / "sandbox"
    sandbox.mkdir()
    r = _download(url, sandbox / "dest")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout.splitlines()[-1]) == {"dest": str(sandbox / "dest")}
    assert os.listdir(sandbox) == ["dest"]  # nothing written beside dest
    want = ["R2R_%s.json" % s for s in E.SPLITS] + ["connectivity/scans.txt"] + \
        ["connectivity/%s_connectivity.json" % s for s in r2r_tools.all_scans(real_dir)]
    assert _files(sandbox / "dest") == sorted(want)
    for rel in want:
        assert _sha(sandbox / "dest" / rel) == _sha(os.path.join(real_dir, rel)), rel
    for rel, sha in r2r_tools.SHA256.items():
        assert _sha(sandbox / "dest" / rel) == sha
    assert E.resolve_data_dir(str(sandbox / "dest")) == str(sandbox / "dest")


def _mirror(real_dir, root):
    os.makedirs(root / "connectivity")
    for s in E.SPLITS:
        shutil.copy(os.path.join(real_dir, "R2R_%s.json" % s), root)
    for f in os.listdir(os.path.join(real_dir, "connectivity")):
        shutil.copy(os.path.join(real_dir, "connectivity", f), root / "connectivity")
    return root


def test_download_refuses_damaged_files(real_dir, serve, tmp_path):
    mirror = _mirror(real_dir, tmp_path / "mirror")
    url = serve(mirror)
    # one wrong byte in a file of known sha256
    good = (mirror / "R2R_val_seen.json").read_bytes()
    (mirror / "R2R_val_seen.json").write_bytes(good[:5000] + bytes([good[5000] ^ 1]) + good[5001:])
    r = _download(url, tmp_path / "d1")
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stdout == ""
    assert r.stderr.strip().splitlines()[-1].startswith("error: ") and "sha256 mismatch" in r.stderr
    assert _files(tmp_path / "d1") == ["R2R_train.json"]  # the damaged file and everything after: not written
    # a truncated connectivity graph (no known sha256: its JSON is checked)
    (mirror / "R2R_val_seen.json").write_bytes(good)
    scans = r2r_tools.all_scans(real_dir)
    conn = mirror / "connectivity" / ("%s_connectivity.json" % scans[10])
    conn.write_bytes(conn.read_bytes()[:-100])
    r = _download(url, tmp_path / "d2")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert "%s_connectivity.json" % scans[10] in r.stderr.strip().splitlines()[-1]
    got = _files(tmp_path / "d2")
    assert len(got) == 4 + 10 and "connectivity/scans.txt" not in got  # no scans.txt: not a complete data dir
    assert not any(os.path.basename(f).startswith(".tmp") for f in got)
    with pytest.raises(E.DataError):
        E.resolve_data_dir(str(tmp_path / "d2"))
    # a missing file
    conn.unlink()
    r = _download(url, tmp_path / "d3")
    assert r.returncode == 2 and "404" in r.stderr and "Traceback" not in r.stderr


def test_download_never_writes_outside_dest(real_dir, serve, tmp_path, monkeypatch):
    mirror = _mirror(real_dir, tmp_path / "mirror")
    (mirror / "connectivity" / "scans.txt").write_text("17DRP5sb8fy\n../../escaped\n")
    monkeypatch.setitem(r2r_tools.SHA256, "connectivity/scans.txt", None)  # a mirror with another scans.txt
    url = serve(mirror)
    sandbox = tmp_path / "sandbox"
    with pytest.raises(E.DataError, match="odd scan id '../../escaped'"):
        r2r_tools.download(str(sandbox / "dest"), url, url + "/connectivity", log=lambda *a, **k: None)
    assert _files(sandbox) == ["dest/" + "R2R_%s.json" % s for s in sorted(E.SPLITS)]
    with pytest.raises(E.DataError, match="download of .* failed"):
        r2r_tools.download(str(sandbox / "dest"), "notaurl", url, log=lambda *a, **k: None)


# ----------------------------------------------------------------------------------------------------------
# Command line: bad input gives one line on stderr and exit code 2


def cli(*args, cwd=ROOT):
    return subprocess.run(conftest.command("support.r2r_tools", *args), capture_output=True, text=True, timeout=120,
                          cwd=cwd)


def assert_user_error(r, match):
    assert r.returncode == 2, (r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in r.stderr, r.stderr
    assert re.search(match, lines[0]), lines[0]
    assert r.stdout == ""


def test_cli_bad_input(synth_dir, tmp_path):
    out = tmp_path / "out.json"
    assert_user_error(cli("--data-dir", synth_dir, "eval", "--split", "val_unknown", "--out", out),
                      "unknown split 'val_unknown'")
    assert_user_error(cli("--data-dir", tmp_path / "nowhere", "eval", "--out", out), "no R2R data in")
    with open(os.path.join(synth_dir, "R2R_val_unseen.json"), "w") as f:
        json.dump([{"scan": "noSuchScan", "path_id": 1, "path": ["x", "y"], "heading": 0, "instructions": ["a"]}], f)
    assert_user_error(cli("--data-dir", synth_dir, "eval", "--split", "val_unseen", "--out", out),
                      "unknown scan 'noSuchScan'")
    assert_user_error(cli("--data-dir", synth_dir, "eval", "--agent", "shortest", "--split", "test", "--out", out),
                      "needs goals")
    assert not out.exists()

    res = tmp_path / "results.json"
    r = cli("--data-dir", synth_dir, "eval", "--agent", "random", "--split", "val_seen", "--out", res)
    assert r.returncode == 0 and json.loads(r.stdout.splitlines()[-1]).keys() == set(E.METRIC_KEYS)
    results = json.loads(res.read_text())
    r = cli("--data-dir", synth_dir, "score", res, "--split", "val_seen")
    assert r.returncode == 0 and json.loads(r.stdout.splitlines()[-1]) == json.loads(
        cli("--data-dir", synth_dir, "eval", "--agent", "random", "--split", "val_seen").stdout.splitlines()[-1])

    def bad_results(obj, match, raw=None):
        p = tmp_path / "bad.json"
        p.write_text(raw if raw is not None else json.dumps(obj))
        assert_user_error(cli("--data-dir", synth_dir, "score", p, "--split", "val_seen"), match)

    bad_results(None, "cannot read results .*bad.json", raw="[{not json")
    bad_results({"instr_id": "11_0"}, "expected a JSON list")
    bad_results(results + [{"instr_id": "77_1", "trajectory": [["a0", 0, 0]]}], "unknown instruction id '77_1'")
    jump = results[:]
    jump[0] = {"instr_id": "11_0", "trajectory": [["a0", 0, 0], ["a6", 0, 0]]}
    bad_results(jump, "step 1 jumps from a0 to a6, which is no edge")
    bad_results(results[:-1], "missing")
    assert_user_error(cli("--data-dir", synth_dir, "score", tmp_path / "none.json", "--split", "val_seen"),
                      "cannot read results")
    assert_user_error(cli("--data-dir", synth_dir, "score", res, "--split", "test"), "no goals")
    # the test split: results for the server, without a score
    r = cli("--data-dir", synth_dir, "eval", "--agent", "random", "--split", "test", "--out", out)
    assert r.returncode == 0 and json.loads(r.stdout.splitlines()[-1]) == {"instructions": 3, "out": str(out)}
    assert [x["instr_id"] for x in json.loads(out.read_text())] == ["31_0", "31_1", "31_2"]


def test_cli_teacher_and_features(synth_dir, tmp_path):
    r = cli("--data-dir", synth_dir, "teacher", "--split", "val_seen")
    assert r.returncode == 0 and json.loads(r.stdout.splitlines()[-1])["reach_20"] == 1.0
    r = cli("--data-dir", synth_dir, "--cache-dir", tmp_path / "c", "features")
    assert r.returncode == 0 and json.loads(r.stdout.splitlines()[-1])["scans"] == 2
    names = sorted(os.listdir(tmp_path / "c" / ("geometry-v%d" % E.GEOMETRY_VERSION)))  # <scan>-<graph digest>.npy
    assert [n.split("-")[0] for n in names] == ["synthA", "synthB"] and all(n.endswith(".npy") for n in names)


def bench_cli(capsys, *args):
    """support.bench's main(argv) in this process, as a finished process: its exit status and what it printed (the
    runs of each tree that --against times are processes of their own)."""
    from support import bench
    capsys.readouterr()
    rc = bench.main([str(a) for a in args])
    out = capsys.readouterr()
    return subprocess.CompletedProcess(args, rc, out.out, out.err)


def test_cli_bench_against_another_checkout(synth_dir, tmp_path, capsys):
    # this checkout against itself, alternating runs: both medians and their ratio (bench train --against runs the
    # same bench_against); one round: the figures, not the timing, are what this checks
    r = bench_cli(capsys, "--data-dir", synth_dir, "sim", "--seconds", "0.2", "--against", ROOT, "--rounds", "1")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout.splitlines()[-1])["steps_per_s"]
    assert out["this"] > 1000 and out["against"] > 1000
    assert out["ratio"] == pytest.approx(out["this"] / out["against"])
    assert "| steps_per_s | %.3f | %.3f | %.2fx |" % (out["against"], out["this"], out["ratio"]) in r.stdout
    r = bench_cli(capsys, "--data-dir", synth_dir, "sim", "--seconds", "0.2")
    assert r.returncode == 0 and list(json.loads(r.stdout.splitlines()[-1])) == ["steps_per_s"]
    assert_user_error(bench_cli(capsys, "--data-dir", synth_dir, "sim", "--against", tmp_path), "not a checkout of this project")
    (tmp_path / "support").mkdir()
    for text, why in (("raise RuntimeError('broken checkout')", "RuntimeError: broken checkout"),
                      ("x = 1", "no figures printed"),  # a checkout that fails or prints nothing: its last word
                      ("import json, sys; print(json.dumps({'steps_per_s': 5})); sys.exit('boom')", "boom")):
        (tmp_path / "support" / "bench.py").write_text(text + "\n")
        r = bench_cli(capsys, "--data-dir", synth_dir, "sim", "--seconds", "0.2", "--against", tmp_path)
        last = r.stderr.strip().splitlines()[-1]  # after the progress line of the round that failed
        assert r.returncode == 2 and "Traceback" not in r.stderr and r.stdout == "", r.stderr
        assert re.fullmatch(r"error: --against: -m support.bench --data-dir .* sim --seconds 0.2 in .* failed: " + why,
                            last)

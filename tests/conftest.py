"""Fixtures: a small synthetic R2R data directory, and the real data of $R2R_DATA (tests skip without it,
or fail with one line when CI is set or R2R_DATA is not a data folder), whole or cut to a few scans (real_few).

The synthetic scan "synthA" is laid out so that headings, navigable sets and teacher actions can be
checked by hand (heading clockwise from +y, as the simulator; positions in metres, z up):

    a6 -- a5 ---- a0 ---- a2         a0 at (0, 0, 1.5), the hub, and from a0:
          (z 3.5)  |  \\               a1: heading   0, 2 m          a2: heading  95, 2 m
                   |   a4 -- a1        a3: heading 182, 3 m          a4: heading  15, 3 m
                  a3                  a5: heading 265, 2 m, 2 m up (45 degrees); a6 2 m beyond a5,
                   |                      0.2 m below it; a7 2 m beyond a3, a dead end
                  a7                  a8 is not included (its edge to a0 must be ignored)

No target lies exactly 30 or 40 degrees off a discrete view or exactly behind it, so that no hand case
hangs on a rounding tie. "synthB" is a second scan (three viewpoints) so that global indices cross scans.
"""
import json
import math
import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)  # env_r2r.py and rpa.py, however pytest is started

SCAN_A, SCAN_B = "synthA", "synthB"


def command(script, *args):
    """The argv of one of the project's commands, run with cwd=ROOT: a file at the top (rpa.py) or a support module
    (support.report)."""
    head = [sys.executable, os.path.join(ROOT, script)] if script.endswith(".py") else [sys.executable, "-m", script]
    return head + [str(a) for a in args]

Z = 1.5


def _polar(heading_deg, d, z=Z, origin=(0.0, 0.0)):
    h = math.radians(heading_deg)
    return (origin[0] + d * math.sin(h), origin[1] + d * math.cos(h), z)


POS_A = {
    "a0": (0.0, 0.0, Z),
    "a1": _polar(0, 2),
    "a2": _polar(95, 2),
    "a3": _polar(182, 3),
    "a4": _polar(15, 3),
    "a5": _polar(265, 2, z=Z + 2),
    "a6": _polar(265, 4, z=Z + 1.8),
    "a7": _polar(182, 5),
    "a8": (5.0, 5.0, Z),
}
EDGES_A = [("a0", "a1"), ("a0", "a2"), ("a0", "a3"), ("a0", "a4"), ("a0", "a5"), ("a5", "a6"),
           ("a3", "a7"), ("a1", "a4"), ("a0", "a8")]
POS_B = {"b0": (10.0, 0.0, 0.5), "b1": (10.3, 2.5, 0.5), "b2": (10.1, 5.0, 0.5)}
EDGES_B = [("b0", "b1"), ("b1", "b2")]

WORDS = "walk past the table and turn left into the hallway then stop by the door".split()


def connectivity(pos, edges, excluded=()):
    """Connectivity JSON items of one scan, in the format of the Matterport3D simulator's files."""
    ids = list(pos)
    adj = {(a, b) for a, b in edges} | {(b, a) for a, b in edges}
    items = []
    for i in ids:
        x, y, z = pos[i]
        items.append({
            "image_id": i,
            "pose": [1, 0, 0, x, 0, 1, 0, y, 0, 0, 1, z, 0, 0, 0, 1],
            "included": i not in excluded,
            "visible": [j != i and ((i, j) in adj or math.dist(pos[i], pos[j]) < 6) for j in ids],
            "unobstructed": [(i, j) in adj for j in ids],
            "height": 1.5,
        })
    return items


def task(path_id, scan, path, pos, heading, n_instr=3):
    d = sum(math.dist(pos[a], pos[b]) for a, b in zip(path[:-1], path[1:]))
    instr = [" ".join(WORDS[(k + path_id) % 5:] + WORDS[: (k + path_id) % 5]) + "." for k in range(n_instr)]
    return {"distance": d, "scan": scan, "path_id": path_id, "path": path, "heading": heading,
            "instructions": instr}


def write_synthetic(root):
    """Write the synthetic data directory into root; returns root."""
    os.makedirs(os.path.join(root, "connectivity"), exist_ok=True)
    for scan, pos, edges, excl in ((SCAN_A, POS_A, EDGES_A, ("a8",)), (SCAN_B, POS_B, EDGES_B, ())):
        with open(os.path.join(root, "connectivity", "%s_connectivity.json" % scan), "w") as f:
            json.dump(connectivity(pos, edges, excl), f)
    with open(os.path.join(root, "connectivity", "scans.txt"), "w") as f:
        f.write("%s\n%s\n" % (SCAN_A, SCAN_B))
    splits = {
        "train": [task(1, SCAN_A, ["a0", "a2"], POS_A, 0.0),
                  task(2, SCAN_A, ["a1", "a0", "a5", "a6"], POS_A, 3.1416),
                  task(3, SCAN_A, ["a7", "a3", "a0", "a1"], POS_A, 0.0),
                  task(4, SCAN_B, ["b0", "b1", "b2"], POS_B, 0.0)],
        "val_seen": [task(11, SCAN_A, ["a0", "a5", "a6"], POS_A, 0.0),
                     task(12, SCAN_A, ["a7", "a3", "a0", "a4"], POS_A, math.pi),
                     task(13, SCAN_B, ["b2", "b1", "b0"], POS_B, math.pi / 2)],
        "val_unseen": [task(21, SCAN_B, ["b0", "b1", "b2"], POS_B, 0.0, n_instr=2),
                       task(22, SCAN_A, ["a6", "a5", "a0", "a2"], POS_A, math.pi / 2, n_instr=2)],
        "test": [{"scan": SCAN_A, "path_id": 31, "path": ["a0"], "heading": 1.0, "instructions": ["go."] * 3}],
    }
    for split, items in splits.items():
        with open(os.path.join(root, "R2R_%s.json" % split), "w") as f:
            json.dump(items, f)
    return str(root)


@pytest.fixture(autouse=True, scope="session")
def _feature_cache(tmp_path_factory):
    """Every feature cache of the session, in-process or in a subprocess, goes to a temporary folder."""
    d = str(tmp_path_factory.mktemp("cache"))
    saved = {k: os.environ.get(k) for k in ("R2R_CACHE", "XDG_CACHE_HOME")}
    os.environ["R2R_CACHE"] = os.path.join(d, "features")
    os.environ["XDG_CACHE_HOME"] = d
    yield d
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture
def synth_dir(tmp_path):
    """A fresh synthetic data directory (two scans, four splits)."""
    return write_synthetic(tmp_path / "r2r")


def real_data_problem():
    """Why $R2R_DATA cannot serve the real-data tests (None when it can), and whether that must fail them:
    it must when CI is set or R2R_DATA is set to something that is not an R2R data folder; a developer
    without the data (R2R_DATA unset, no CI) gets skips, as `bash train.sh test` without data always did."""
    d = os.environ.get("R2R_DATA", "")
    ci = os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")
    if d and os.path.isfile(os.path.join(d, "connectivity", "scans.txt")):
        return None, False
    if d:
        return "R2R_DATA=%s is not an R2R data folder (no connectivity/scans.txt)" % d, True
    if ci:
        return "CI is set and R2R_DATA is not: the real-data tests need the R2R data", True
    return "R2R_DATA is not set to the R2R data", False


@pytest.fixture(scope="session")
def real_dir():
    """The real R2R data of $R2R_DATA. Without it the real-data tests skip, or fail with one line where
    real_data_problem() says they must."""
    why, fail = real_data_problem()
    if why and fail:
        pytest.fail(why, pytrace=False)
    if why:
        pytest.skip(why)
    return os.environ["R2R_DATA"]


# Six small scans of the real data (20 to 50 viewpoints each): two of val_unseen, four of train and val_seen.
FEW_SCANS = ("8194nk5LbLH", "x8F5xyUWy9e", "Pm6F8kyY3z2", "17DRP5sb8fy", "jh4fc5c5qoQ", "JF19kD82Mey")


def cut_to_scans(real_dir, root, scans):
    """Write into root the data folder real_dir cut to the tasks of scans (train, val_seen, val_unseen; the
    connectivity folder and R2R_test.json linked, not copied); returns root. The links point at the absolute path
    of real_dir: a relative one (.ci/run's R2R_DATA=../shared/r2r) would be read from root and dangle."""
    real_dir = os.path.abspath(real_dir)
    os.symlink(os.path.join(real_dir, "connectivity"), os.path.join(root, "connectivity"))
    os.symlink(os.path.join(real_dir, "R2R_test.json"), os.path.join(root, "R2R_test.json"))
    for split in ("train", "val_seen", "val_unseen"):
        with open(os.path.join(real_dir, "R2R_%s.json" % split)) as f:
            items = [t for t in json.load(f) if t["scan"] in scans]
        assert items, "no %s task of %s in %s" % (split, ", ".join(scans), real_dir)
        with open(os.path.join(root, "R2R_%s.json" % split), "w") as f:
            json.dump(items, f)
    assert os.path.isfile(os.path.join(root, "connectivity", "scans.txt")), root
    return str(root)


@pytest.fixture(scope="session")
def real_few(real_dir, tmp_path_factory):
    """The real data of $R2R_DATA cut to the tasks of FEW_SCANS (train 158 paths, val_seen 16, val_unseen 62; every
    graph kept, test as it is): enough for the smoke phases and train.sh's smoke pipeline. On the whole data they
    load 72 scans: their geometric features (35 s once per session on the 2-core machine) and, in each process,
    their graphs and the train split's 14,000 instructions (5 s); on these six, under a second."""
    return cut_to_scans(real_dir, str(tmp_path_factory.mktemp("r2r_few")), FEW_SCANS)


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: takes a minute or more (train.sh end to end); "
                                       "leave out with -m 'not slow'")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """A test skipped by its own marker for want of $R2R_DATA (reason naming R2R_DATA) fails instead, with
    real_dir's one line, where real_data_problem() says it must."""
    outcome = yield
    rep = outcome.get_result()
    if rep.skipped and isinstance(rep.longrepr, tuple) and "R2R_DATA" in str(rep.longrepr[2]):
        why, fail = real_data_problem()
        if why and fail:
            rep.outcome, rep.longrepr = "failed", "Failed: %s" % why


@pytest.fixture(scope="module")
def one_torch_thread():
    """Small batches on a shared 2-core machine: one torch thread is several times faster than two that spin."""
    import torch
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)


def load_synthetic(d):
    """The synthetic data directory d, loaded as rpa.py loads it: (data_dir, world, {split: episodes}, vocab)."""
    import rpa
    from support import runs
    world, eps, vocab = runs.load_splits(rpa.make_config("smoke", data_dir=d), ["train", "val_seen", "val_unseen"])
    return d, world, eps, vocab


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    """The synthetic data, loaded as rpa.py loads it: (data_dir, world, {split: episodes}, vocab)."""
    return load_synthetic(write_synthetic(tmp_path_factory.mktemp("r2r")))


# ----------------------------------------------------------------------------------------------------------
# Shared by the tests of the models and the phases (test_policy, test_envmodel, test_lookahead, test_returns,
# test_training, test_infer_numpy). torch and rpa are imported inside: a pytest run of conftest alone (the
# probe of test_reliability.py) must not pay for torch.

needs_data = pytest.mark.skipif(
    not os.path.isfile(os.path.join(os.environ.get("R2R_DATA", ""), "connectivity", "scans.txt")),
    reason="needs the R2R data ($R2R_DATA)")


@pytest.fixture(scope="session")
def smoke_real(real_few):
    """val_seen and val_unseen of a few scans of the real data (real_few) on the smoke preset, (cfg, world,
    episodes, vocab): the smoke phases train on val_seen to stay fast."""
    import rpa
    from support import runs
    cfg = rpa.make_config("smoke", data_dir=real_few)
    world, eps, vocab = runs.load_splits(cfg, ["val_seen", "val_unseen"])
    return cfg, world, eps, vocab


def smoke(d, **kw):
    import rpa
    return rpa.make_config("smoke", data_dir=d, **kw)


def recorded(env, idx):
    """env.reset(idx), and the list that collects every observation the rollout then sees."""
    seen = [env.reset(idx)]
    step = env.step

    def rec(a):
        seen.append(step(a))
        return seen[-1]

    env.step = rec
    return seen[0], seen


def agent(vocab, cfg, rpa_=False, seed=0):
    import torch
    import env_r2r as E
    import rpa
    torch.manual_seed(seed)
    return rpa.Agent(len(vocab), E.GEOMETRY_DIM, cfg, rpa=rpa_)


def forward_loving(model):
    """The agent's last layer gets +50 on forward: it takes forward wherever it is allowed to."""
    import torch
    import env_r2r as E
    with torch.no_grad():
        last = model.predictor.fc3 if model.rpa and not model.cfg.predictor_residual else model.policy.head.fc2
        last.bias[E.FORWARD] += 50.0
    return model

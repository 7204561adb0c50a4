"""Tests of infer_numpy.py: the NumPy agent against rpa.py's PyTorch agent on the same exported weights.

Random weights of the smoke preset, for the model-free agent and RPA with shared and separate look-ahead
weights (and J = 3, M = 3): per-step logits agree to 1e-4 and the greedy actions and trajectories are
identical, on the synthetic episodes of conftest.py and on 200 real val_unseen episodes; the CLI without
torch equals rpa.evaluate; then every refusal of the loader.
"""
import json
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest
import torch

import bench_infer
import conftest
import env_r2r as E
import infer_numpy as N
import rpa

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# name: (phase, share_lookahead, seed). The seeds give agents that take several different actions and stop
# some episodes early on the real episodes (test_parity_real checks that, so the test cannot go weak).
VARIANTS = {"model_free": ("rl", True, 0), "rpa_shared": ("rpa", True, 2), "rpa_separate": ("rpa", False, 0),
            "rpa_residual": ("rpa", True, 2)}  # + env_residual and predictor_residual (the cpu preset's)
RESIDUAL = dict(env_residual=True, predictor_residual=True)
# python -c NO_TORCH SCRIPT ARGS...: runs SCRIPT with `import torch` failing
NO_TORCH = ("import sys, runpy; sys.modules['torch'] = None; sys.argv = sys.argv[1:]; "
            "runpy.run_path(sys.argv[0], run_name='__main__')")


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def make(variant, vocab, feature_dim, path):
    """(torch model, NumPy params, meta) of one variant, through rpa.export."""
    phase, share, seed = VARIANTS[variant]
    model, ckpt = bench_infer.random_agent(vocab, feature_dim, "smoke", phase, share, seed, spread=3.0, stop_bias=1.0,
                                           **(RESIDUAL if variant == "rpa_residual" else {}))
    params, meta = bench_infer.exported(ckpt, str(path))
    return model, params, meta


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    d = conftest.write_synthetic(tmp_path_factory.mktemp("r2r"))
    vocab = E.build_vocab(E.load_tasks(d, "train"))
    world, episodes, _ = E.load(d, "val_seen,val_unseen", vocab=vocab)
    return d, world, episodes, vocab


@pytest.fixture(scope="module")
def real(real_dir):
    """val_unseen (the tests decode its first 200 episodes); the data's feature cache when it holds every scan."""
    vocab = E.build_vocab(E.load_tasks(real_dir, "train"))
    scans = {t["scan"] for t in E.load_tasks(real_dir, "val_unseen")}
    cache = os.path.join(real_dir, "features")
    kw = {"cache_dir": cache} if all(os.path.isfile(E.geometry_cache_path(cache, s, E.read_connectivity(real_dir, s)[1:]))
                                     for s in scans) else {}
    world, episodes, _ = E.load(real_dir, "val_unseen", vocab=vocab, **kw)
    return world, episodes, vocab


def check_parity(pairs, summary):
    for lt, ln, at, an, _ in pairs:  # (T, B, A), (T, B, A), (T, B), (T, B)
        assert ln.dtype == np.float32 and lt.shape == ln.shape
        np.testing.assert_allclose(ln, lt, rtol=0, atol=1e-4)
        np.testing.assert_array_equal(an, at)
    assert summary["same_actions"] == summary["episodes"] and summary["same_results"]


# ----------------------------------------------------------------------------------------------------------
# The import chain and the key layout


def test_no_torch_in_the_import_chain():
    code = "import sys, infer_numpy; print(sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'rpa')))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


@pytest.mark.parametrize("variant", VARIANTS)
def test_expected_shapes_are_the_state_dict(variant, synth, tmp_path):
    _, world, _, vocab = synth
    model, _, meta = make(variant, vocab, world.feature_dim, tmp_path / "m.npz")
    assert N.expected_shapes(meta) == {k: tuple(v.shape) for k, v in model.state_dict().items()}


# ----------------------------------------------------------------------------------------------------------
# Parity


@pytest.mark.parametrize("variant", VARIANTS)
def test_parity_synthetic(variant, synth, tmp_path):
    _, world, episodes, vocab = synth
    model, params, meta = make(variant, vocab, world.feature_dim, tmp_path / "m.npz")
    pairs, summary = bench_infer.compare(model, params, meta, world, episodes, batch_size=8)
    check_parity(pairs, summary)
    assert summary["same_metrics"] and summary["episodes"] == len(episodes) == 13


@pytest.mark.parametrize("share", [True, False])
def test_parity_other_look_ahead_sizes(share, synth, tmp_path):
    """J = 3 rollouts of depth M = 3: the look-ahead policy steps twice in imagination, carrying its state."""
    _, world, episodes, vocab = synth
    model, ckpt = bench_infer.random_agent(vocab, world.feature_dim, "smoke", "rpa", share, 1, spread=3.0, J=3, depth=3,
                                           traj_hidden=8)
    params, meta = bench_infer.exported(ckpt, str(tmp_path / "m.npz"))
    assert meta["config"]["J"] == 3 and meta["config"]["depth"] == 3
    check_parity(*bench_infer.compare(model, params, meta, world, episodes, batch_size=8))


@pytest.mark.parametrize("variant", VARIANTS)
def test_parity_real(variant, real, tmp_path):
    world, episodes, vocab = real
    model, params, meta = make(variant, vocab, world.feature_dim, tmp_path / "m.npz")
    pairs, summary = bench_infer.compare(model, params, meta, world, episodes, batch_size=100, idx=np.arange(200))
    check_parity(pairs, summary)
    taken = np.concatenate([a[act] for _, _, a, _, act in pairs])  # the actions of running episodes
    steps = np.concatenate([act.sum(0) for *_, act in pairs])  # (200,) actions per episode
    assert len(set(taken.tolist())) >= 3, "a degenerate random agent: %s" % np.bincount(taken, minlength=6)
    assert (steps < meta["config"]["max_steps"]).any() and (steps == meta["config"]["max_steps"]).any()


def test_cli_without_torch_equals_rpa_evaluate(synth, tmp_path):
    d, world, _, vocab = synth
    model, _, _ = make("rpa_separate", vocab, world.feature_dim, tmp_path / "m.npz")
    _, episodes, _ = E.load(d, "val_seen", vocab=vocab)
    metrics, results = rpa.evaluate(model, world, episodes, 100, torch.device("cpu"))
    out = tmp_path / "results.json"
    cli = subprocess.run([sys.executable, "-c", NO_TORCH, "infer_numpy.py", str(tmp_path / "m.npz"), "--split",
                          "val_seen", "--data-dir", d, "--out", str(out)], cwd=ROOT, capture_output=True, text=True)
    assert cli.returncode == 0, cli.stderr
    assert json.loads(cli.stdout.splitlines()[-1]) == metrics
    assert "SPL" in cli.stdout.splitlines()[-3]  # the human table above the JSON
    assert json.loads(out.read_text()) == results


def test_cli_limit_equals_rpa_eval_limit(synth, tmp_path):
    """--limit N: the first N instructions, as `rpa.py eval --limit N` (train.sh passes both the same EVAL_LIMIT)."""
    d, world, _, vocab = synth
    model, _, _ = make("model_free", vocab, world.feature_dim, tmp_path / "m.npz")
    _, episodes, _ = E.load(d, "val_seen", vocab=vocab)
    metrics, results = rpa.evaluate(model, world, episodes, 100, torch.device("cpu"), limit=4)
    out = tmp_path / "results.json"
    cli = subprocess.run([sys.executable, os.path.join(ROOT, "infer_numpy.py"), str(tmp_path / "m.npz"), "--split",
                          "val_seen", "--data-dir", d, "--limit", "4", "--out", str(out)], capture_output=True, text=True)
    assert cli.returncode == 0, cli.stderr
    assert len(results) == 4 and json.loads(out.read_text()) == results
    assert json.loads(cli.stdout.splitlines()[-1]) == metrics


# ----------------------------------------------------------------------------------------------------------
# Refusals: one line on stderr, exit 2, nothing written


def rewrite(src, dst, edit):
    """Copy an export with edit(arrays, meta) applied; edit may drop __meta__ by returning False."""
    with np.load(src, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    meta = json.loads(str(arrays["__meta__"]))
    if edit(arrays, meta) is not False:
        arrays["__meta__"] = np.array(json.dumps(meta))
    else:
        del arrays["__meta__"]
    np.savez(dst, **arrays)


def _set(d, k, v):
    d[k] = v


BAD = {
    "format": (lambda a, m: _set(m, "format", 2), "export format 2; this infer_numpy.py reads format 1"),
    "missing key": (lambda a, m: a.pop("predictor.4.bias"), "1 missing key(s) for a rpa model, e.g. predictor.4.bias"),
    "unexpected key": (lambda a, m: _set(a, "policy.extra", np.zeros(3, np.float32)), "unexpected key(s)"),
    "look-ahead keys of another config": (lambda a, m: _set(m["config"], "share_lookahead", True),
                                          "unexpected key(s) for a rpa model with share_lookahead=True, e.g. lookahead_"),
    "shape": (lambda a, m: _set(a, "traj_encoder.weight_hh", a["traj_encoder.weight_hh"][:, :-1]),
              "traj_encoder.weight_hh has shape (64, 15); the config, vocabulary and feature_dim give (64, 16)"),
    "vocabulary": (lambda a, m: m["vocab"].pop(), "encoder.embedding.weight has shape"),
    "config": (lambda a, m: _set(m["config"], "hidden", 32), "has shape"),
    "dtype": (lambda a, m: _set(a, "policy.head.2.bias", np.zeros(6, np.int64)), "dtype int64; expected float32"),
    "object array": (lambda a, m: _set(a, "policy.head.2.bias", np.array([None] * 6, dtype=object)),
                     "'policy.head.2.bias' holds Python objects (pickled data); refused"),
    "no meta": (lambda a, m: False, "no __meta__"),
}


@pytest.fixture(scope="module")
def good_export(synth, tmp_path_factory):
    _, world, _, vocab = synth
    path = tmp_path_factory.mktemp("export") / "good.npz"
    make("rpa_separate", vocab, world.feature_dim, path)
    return path


def refusals(good, tmp_path):
    """(case, path, message) of every bad file: edited exports, then files that are no .npz at all."""
    for case, (edit, msg) in BAD.items():
        path = tmp_path / ("%s.npz" % case.replace(" ", "_"))
        rewrite(good, path, edit)
        yield case, path, msg
    (tmp_path / "pickle.npz").write_bytes(pickle.dumps({"__meta__": "{}"}))
    yield "pickle", tmp_path / "pickle.npz", "is not an .npz of `rpa.py export`"
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 not really a zip")
    yield "junk", tmp_path / "junk.npz", "is not an .npz of `rpa.py export`"
    np.save(tmp_path / "one.npy", np.zeros(3, np.float32))
    yield "npy", tmp_path / "one.npy", "is a single array, not an .npz"
    yield "absent", tmp_path / "absent.npz", "no model at"


def test_refusals_in_process(good_export, tmp_path):
    N.load(str(good_export))  # the unedited export loads
    for case, path, msg in refusals(good_export, tmp_path):
        with pytest.raises(E.DataError) as err:
            N.load(str(path))
        assert msg in str(err.value), case


def test_refusals_from_the_cli(good_export, synth, tmp_path):
    for case, path, msg in refusals(good_export, tmp_path):
        out = tmp_path / "results.json"
        cli = subprocess.run([sys.executable, os.path.join(ROOT, "infer_numpy.py"), str(path), "--split", "val_seen",
                              "--data-dir", synth[0], "--out", str(out)], capture_output=True, text=True)
        assert cli.returncode == 2 and cli.stdout == "", case
        lines = cli.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and msg in lines[0], (case, cli.stderr)
        assert not out.exists(), case

"""Tests of infer_numpy.py: the NumPy agent against rpa.py's PyTorch agent on the same exported weights
(the whole agent of Sec. 3: encoder, policy, look-ahead, action predictor; docs/numpy.md).

On the smoke preset, for xe, rl, RPA (with the cpu preset's residual environment model and action predictor),
RPA as the paper (no residuals) and RPA with imagination zeros, and the progress head (Config.progress, beyond the
paper) in RPA, in RPA with imagination zeros and in rl (where it never acts), with random weights and with weights
trained for a few iterations by rpa.py's own phases: per-step logits allclose (rtol = atol = 1e-5, float32) and
identical greedy actions and trajectories, on the synthetic episodes of conftest.py and (random weights) on 200 real
val_unseen episodes; other J and M; the forward mask of the NumPy rollout; the CLI without torch, from a folder
holding only infer_numpy.py and env_r2r.py, equals rpa.evaluate; then every refusal of the loader, and of the export.
"""
import dataclasses
import io
import json
import os
import shutil
import subprocess
import sys
import zipfile

import numpy as np
import pytest
import torch

from conftest import agent, forward_loving, recorded, smoke
import conftest
import env_r2r as E
import infer_numpy as N
import rpa
from support import bench as bench_infer
from support import parity, report
from support import runs
from support import runs as R
import pickle
import struct

ROOT = conftest.ROOT
pytestmark = pytest.mark.usefixtures("one_torch_thread")


RESIDUAL = dict(env_residual=True, predictor_residual=True)  # the cpu preset's deviations


# name: (phase, config overrides, seed of the random weights). The seeds give random agents that take several
# different actions and stop some episodes early on the real episodes (test_parity_real checks that).
VARIANTS = {"xe": ("xe", {}, 0), "rl": ("rl", {}, 0), "rpa": ("rpa", RESIDUAL, 2),
            "rpa_paper": ("rpa", dict(env_residual=False, predictor_residual=False), 2),
            "rpa_zeros": ("rpa", dict(RESIDUAL, imagination="zeros"), 2),
            "rpa_progress": ("rpa", dict(RESIDUAL, progress=True), 2),
            "rpa_paper_progress": ("rpa", dict(env_residual=False, predictor_residual=False, progress=True), 2),
            "rpa_zeros_progress": ("rpa", dict(RESIDUAL, imagination="zeros", progress=True), 2),
            "rl_progress": ("rl", dict(progress=True), 0)}
PROGRESS = [v for v, (_, overrides, _) in VARIANTS.items() if overrides.get("progress")]


TOL = dict(rtol=1e-5, atol=1e-5)


# python -c NO_TORCH SCRIPT ARGS...: runs SCRIPT with `import torch` failing
NO_TORCH = ("import sys, runpy; sys.modules['torch'] = None; sys.argv = sys.argv[1:]; "
            "runpy.run_path(sys.argv[0], run_name='__main__')")
NO_TORCH_MODULE = NO_TORCH.replace("run_path", "run_module").replace("sys.argv[0], run_name", "sys.argv[0], "
                                                                     "alter_sys=True, run_name")  # -m MODULE


def make(variant, vocab, feature_dim, path):
    """(torch model, NumPy params, meta) of one variant with random weights, through runs.export."""
    phase, overrides, seed = VARIANTS[variant]
    model, ckpt = bench_infer.random_agent(vocab, feature_dim, "smoke", phase, seed, spread=3.0, stop_bias=1.0,
                                           **overrides)
    params, meta = bench_infer.exported(ckpt, str(path))
    return model, params, meta


@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    d = conftest.write_synthetic(tmp_path_factory.mktemp("r2r"))
    vocab = E.build_vocab(E.load_tasks(d, "train"))
    world, episodes, _ = E.load(d, "val_seen,val_unseen", vocab=vocab)
    return d, world, episodes, vocab


@pytest.fixture(scope="module")
def trained(synth, tmp_path_factory):
    """{variant: (torch model, params, meta)} of agents trained by rpa.py's phases for the smoke preset's 4
    iterations on the synthetic train split: xe, rl from it (and rl with the progress head), environment models
    (with and without env_residual), then each RPA variant from rl and its environment model. Their world is the
    synthetic val splits'."""
    d, world, episodes, vocab = synth
    out = tmp_path_factory.mktemp("runs")
    cfg = lambda **kw: rpa.make_config("smoke", data_dir=d, **kw)  # noqa: E731
    w, eps, _ = runs.load_splits(cfg(), ["train", "val_seen", "val_unseen"], vocab)
    val = {k: eps[k] for k in ("val_seen", "val_unseen")}
    path = lambda name: str(out / name / "last.pt")  # noqa: E731
    rpa.train_policy(cfg(), "xe", w, eps["train"], val, vocab, str(out / "xe"), quiet=True)
    rpa.train_policy(cfg(), "rl", w, eps["train"], val, vocab, str(out / "rl"), init=path("xe"), quiet=True)
    for residual in (False, True):
        rpa.train_envmodel(cfg(env_residual=residual), w, eps["train"], val, vocab, str(out / ("env%d" % residual)),
                           quiet=True)
    models = {}
    for variant, (phase, overrides, _) in VARIANTS.items():
        if phase == "rpa":
            c = cfg(**overrides)
            rpa.train_policy(c, "rpa", w, eps["train"], val, vocab, str(out / variant), init=path("rl"),
                             envmodel=path("env%d" % c.env_residual), quiet=True)
        elif variant != phase:  # a model-free variant (the progress head's): rl from xe
            rpa.train_policy(cfg(**overrides), phase, w, eps["train"], val, vocab, str(out / variant),
                             init=path("xe"), quiet=True)
        ckpt = runs.load_checkpoint(path(variant), rpa.Config, ("xe", "rl", "rpa"), vocab, world.feature_dim)
        model = rpa.agent_from_checkpoint(ckpt, path(variant))
        params, meta = bench_infer.exported(ckpt, str(out / (variant + ".npz")))
        assert meta["iteration"] == 4 and meta["config"] == dataclasses.asdict(model.cfg)
        models[variant] = model.eval(), params, meta
    return models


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
    for lt, ln, at, an, active in pairs:  # (T, B, A), (T, B, A), (T, B), (T, B), (T, B)
        assert ln.dtype == np.float32 and lt.shape == ln.shape
        np.testing.assert_allclose(ln[active], lt[active], **TOL)  # NumPy computes running episodes only
        np.testing.assert_array_equal(an, at)
    assert summary["same_actions"] == summary["episodes"] and summary["same_results"]


# ----------------------------------------------------------------------------------------------------------
# The import chain and the key layout


def test_no_torch_in_the_import_chain():
    code = "import sys, infer_numpy; assert 'torch' not in sys.modules, 'torch imported'; print(sorted(sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert not [m for m in eval(out.stdout) if m.split(".")[0] in ("torch", "rpa", "runs")]


def test_the_export_format_is_one_number():
    assert runs.EXPORT_FORMAT is N.EXPORT_FORMAT == 3


@pytest.mark.parametrize("variant", VARIANTS)
def test_the_layout_is_the_state_dict(variant, synth, tmp_path):
    """The shapes the loader asks of an export are exactly those of the torch model's state_dict."""
    _, world, _, vocab = synth
    model, params, meta = make(variant, vocab, world.feature_dim, tmp_path / "m.npz")
    assert N.shapes(meta["phase"], meta["config"], len(vocab), world.feature_dim) == \
        {k: tuple(v.shape) for k, v in model.state_dict().items()}


# ----------------------------------------------------------------------------------------------------------
# Parity


@pytest.mark.parametrize("variant", VARIANTS)
def test_parity_synthetic_random_weights(variant, synth, tmp_path):
    _, world, episodes, vocab = synth
    model, params, meta = make(variant, vocab, world.feature_dim, tmp_path / "m.npz")
    pairs, summary = bench_infer.compare(model, params, meta, world, episodes, batch_size=8)
    check_parity(pairs, summary)
    assert summary["same_metrics"] and summary["episodes"] == len(episodes) == 13


@pytest.mark.parametrize("variant", VARIANTS)
def test_parity_synthetic_trained_weights(variant, synth, trained):
    _, world, episodes, _ = synth
    model, params, meta = trained[variant]
    pairs, summary = bench_infer.compare(model, params, meta, world, episodes, batch_size=8)
    check_parity(pairs, summary)
    assert summary["same_metrics"] and summary["episodes"] == len(episodes) == 13
    if meta["config"]["predictor_residual"]:  # training moved the predictor's last layer off its zero start
        assert np.abs(params["predictor"]["fc3"]["weight"]).max() > 0
    assert ("progress" in params) == meta["config"]["progress"]


@pytest.mark.parametrize("variant", PROGRESS)
def test_the_progress_head_acts_only_through_the_look_ahead(variant, synth, tmp_path):
    """The NumPy agent with its progress head and without it (params["progress"] removed): in RPA the head's
    rewards replace f_reward's in imagination, so the first step's logits move (the parity tests above therefore see
    whether the head is read, and where); under imagination zeros and in rl, where rpa.py never acts with it, the
    logits are the same to the bit."""
    _, world, episodes, vocab = synth
    _, params, meta = make(variant, vocab, world.feature_dim, tmp_path / "m.npz")
    env = E.R2RBatch(world, episodes, 8, max_steps=meta["config"]["max_steps"])
    logits = [N.rollout(p, meta["config"], env, env.reset(np.arange(8)))[0]
              for p in (params, {k: v for k, v in params.items() if k != "progress"})]
    if VARIANTS[variant][1].get("imagination") != "zeros" and VARIANTS[variant][0] == "rpa":
        assert np.abs(logits[0][0] - logits[1][0]).max() > 1e-3  # the first step: every episode running
    else:
        np.testing.assert_array_equal(logits[0], logits[1])


@pytest.mark.parametrize("J, depth", [(3, 3), (2, 1)])
def test_parity_other_look_ahead_sizes(J, depth, synth, tmp_path):
    """M = 3: the look-ahead policy steps twice in imagination, carrying its state; M = 1: not at all."""
    _, world, episodes, vocab = synth
    model, ckpt = bench_infer.random_agent(vocab, world.feature_dim, "smoke", "rpa", 1, spread=3.0, J=J, depth=depth,
                                           traj_hidden=8, **RESIDUAL)
    params, meta = bench_infer.exported(ckpt, str(tmp_path / "m.npz"))
    assert meta["config"]["J"] == J and meta["config"]["depth"] == depth
    check_parity(*bench_infer.compare(model, params, meta, world, episodes, batch_size=8))


# xe's random agent is rl's. The progress head on real data in the paper's form: with the residual environment model
# this random agent's imagined states reach |s'| = 57, and float32 rounding reaches 2e-5 in small logits (rpa.py's own
# float32 is 1.1e-5 from float64 there; rpa's is 1.3e-5, in logits large enough for rtol)
@pytest.mark.parametrize("variant", ["rl", "rpa", "rpa_paper", "rpa_zeros", "rpa_paper_progress"])
def test_parity_real(variant, real, tmp_path):
    world, episodes, vocab = real
    model, params, meta = make(variant, vocab, world.feature_dim, tmp_path / "m.npz")
    pairs, summary = bench_infer.compare(model, params, meta, world, episodes, batch_size=100, idx=np.arange(200))
    check_parity(pairs, summary)
    taken = np.concatenate([a[act] for _, _, a, _, act in pairs])  # the actions of running episodes
    steps = np.concatenate([act.sum(0) for *_, act in pairs])  # (200,) actions per episode
    assert len(set(taken.tolist())) >= 3, "a degenerate random agent: %s" % np.bincount(taken, minlength=6)
    assert (steps < meta["config"]["max_steps"]).any() and (steps == meta["config"]["max_steps"]).any()


@pytest.mark.parametrize("variant", ["rpa", "rpa_progress"])
def test_float32_throughout(variant, synth, tmp_path, monkeypatch):
    """No silent upcast to float64: every array that a layer function takes or returns in a rollout is float32."""
    _, world, episodes, vocab = synth
    _, params, meta = make(variant, vocab, world.feature_dim, tmp_path / "m.npz")
    seen = set()
    for name in ("linear", "mlp", "lstm_cell", "sigmoid", "attend", "environment_model", "look_ahead", "act"):
        def spy(*args, _f=getattr(N, name), **kw):
            out = _f(*args, **kw)
            seen.update(x.dtype for x in (*args, *kw.values(), *(out if isinstance(out, tuple) else (out,)))
                        if isinstance(x, np.ndarray) and x.dtype.kind == "f")
            return out
        monkeypatch.setattr(N, name, spy)
    env = E.R2RBatch(world, episodes, 8, max_steps=meta["config"]["max_steps"])
    logits, _ = N.rollout(params, meta["config"], env, env.reset(np.arange(8)))
    assert seen == {np.dtype(np.float32)} and logits.dtype == np.float32


@pytest.mark.parametrize("variant", ["rpa", "rpa_progress"])
def test_the_two_files_alone_without_torch_equal_rpa_evaluate(variant, synth, trained, tmp_path):
    """A constrained user's evaluation (docs/numpy.md): only infer_numpy.py and env_r2r.py, copied into an empty
    folder and run there with PYTHONPATH cleared and `import torch` failing, score an exported smoke RPA model (and
    one with the progress head) as rpa.evaluate (what `rpa.py eval` runs) does: the same metrics JSON and results
    file. Planted bug caught: infer_numpy.py importing `from support import r2r_tools` (NumPy only, so a run from the
    checkout still passes)."""
    d, world, _, vocab = synth
    model, _, meta = trained[variant]
    _, episodes, _ = E.load(d, "val_seen", vocab=vocab)
    metrics, results = rpa.evaluate(model, world, episodes, 100, torch.device("cpu"))
    npz, out, alone = tmp_path / "m.npz", tmp_path / "results.json", tmp_path / "alone"
    runs.export({**meta, "model": model.state_dict()}, str(npz))
    alone.mkdir()
    for name in ("infer_numpy.py", "env_r2r.py"):
        shutil.copy(os.path.join(ROOT, name), alone / name)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}  # PYTHONPATH and the like cleared
    cli = subprocess.run([sys.executable, "-c", NO_TORCH, "infer_numpy.py", str(npz), "--split", "val_seen",
                          "--data-dir", d, "--out", str(out)], cwd=alone, env=env, capture_output=True, text=True)
    assert cli.returncode == 0, cli.stderr
    assert json.loads(cli.stdout.splitlines()[-1]) == metrics
    assert "SPL" in cli.stdout.splitlines()[-3]  # the human table above the JSON
    assert json.loads(out.read_text()) == results
    assert set(os.listdir(alone)) - {"__pycache__"} == {"env_r2r.py", "infer_numpy.py"}  # and nothing written there


def test_cli_limit_equals_rpa_eval_limit(synth, tmp_path):
    """--limit N: the first N instructions, as `rpa.py eval --limit N` (train.sh passes both the same EVAL_LIMIT)."""
    d, world, _, vocab = synth
    model, _, _ = make("rl", vocab, world.feature_dim, tmp_path / "m.npz")
    _, episodes, _ = E.load(d, "val_seen", vocab=vocab)
    metrics, results = rpa.evaluate(model, world, episodes, 100, torch.device("cpu"), limit=4)
    out = tmp_path / "results.json"
    cli = subprocess.run([sys.executable, os.path.join(ROOT, "infer_numpy.py"), str(tmp_path / "m.npz"), "--split",
                          "val_seen", "--data-dir", d, "--limit", "4", "--out", str(out)], capture_output=True, text=True)
    assert cli.returncode == 0, cli.stderr
    assert len(results) == 4 and json.loads(out.read_text()) == results
    assert json.loads(cli.stdout.splitlines()[-1]) == metrics


def test_bench_infer_help():
    out = subprocess.run([sys.executable, "-m", "support.bench", "infer", "--help"], capture_output=True, text=True,
                         cwd=ROOT)
    assert out.returncode == 0 and "--parity" in out.stdout and "--ckpt" in out.stdout


# ----------------------------------------------------------------------------------------------------------
# Refusals: one line on stderr, exit 2, nothing written


def rewrite(src, dst, edit):
    """Copy an export with edit(arrays, meta) applied (the edited meta is written unless edit replaced __meta__)."""
    with np.load(src, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    raw = arrays["__meta__"]
    meta = json.loads(str(raw))
    edit(arrays, meta)
    if arrays.get("__meta__") is raw:
        arrays["__meta__"] = np.array(json.dumps(meta))
    np.savez(dst, **arrays)


def _set(d, k, v):
    d[k] = v


def _rename(a, old, new):
    for k in [k for k in a if k.startswith(old)]:
        a[new + k[len(old):]] = a.pop(k)


def _cut(a, key):  # the last output of a layer: its weight's last row and its bias's last entry
    a[key + ".weight"], a[key + ".bias"] = a[key + ".weight"][:-1], a[key + ".bias"][:-1]


def _nan(a, key, value=np.nan):
    a[key] = a[key].copy()
    a[key].flat[0] = value


LA = "lookahead.traj_encoder.weight_hh"


BAD = {  # case: (edit, what the one line says)
    "format": (lambda a, m: _set(m, "format", 2), "export format 2; this infer_numpy.py reads format 3"),
    "no meta": (lambda a, m: a.pop("__meta__"), "no __meta__ JSON, not an export of rpa.py"),
    "meta not JSON": (lambda a, m: _set(a, "__meta__", np.array("{")), "no __meta__ JSON"),
    "meta phase": (lambda a, m: _set(m, "phase", "envmodel"), "__meta__ lacks or has a bad phase"),
    "meta vocab": (lambda a, m: _set(m, "vocab", [1, 2]), "__meta__ lacks or has a bad vocab"),
    "meta config": (lambda a, m: _set(m, "config", [1]), "__meta__ lacks or has a bad config"),
    "meta J": (lambda a, m: _set(m["config"], "J", 6), "__meta__ lacks or has a bad config"),
    "meta imagination": (lambda a, m: _set(m["config"], "imagination", "dreams"), "__meta__ lacks or has a bad config"),
    "meta size": (lambda a, m: _set(m["config"], "hidden", 1.5), "__meta__ lacks or has a bad config"),
    "missing key": (lambda a, m: a.pop("predictor.fc3.bias"),
                    "1 missing and 0 unexpected key(s) for a rpa model, e.g. predictor.fc3.bias"),
    "unexpected key": (lambda a, m: _set(a, "policy.extra", np.zeros(3, np.float32)),
                       "0 missing and 1 unexpected key(s) for a rpa model, e.g. policy.extra"),
    "look-ahead keys of a model-free phase": (lambda a, m: _set(m, "phase", "rl"),
                                              "0 missing and 23 unexpected key(s) for a rl model, e.g. lookahead."),
    "keys of format 2": (lambda a, m: _rename(a, "predictor.fc", "predictor."),
                         "6 missing and 6 unexpected key(s) for a rpa model, e.g. predictor.fc1.bias"),
    "shape": (lambda a, m: _set(a, LA, a[LA][:, :-1]), LA + " is float32 (64, 15); "
              "its config, vocabulary and feature_dim need float (64, 16)"),
    "layers that do not chain": (lambda a, m: _cut(a, "predictor.fc2"), "predictor.fc2.weight is float32 (255, 512);"),
    "a 1-D embedding": (lambda a, m: _set(a, "policy.action_embedding.weight", a["policy.action_embedding.weight"][0]),
                        "policy.action_embedding.weight is float32 (8,);"),
    "a bias of one": (lambda a, m: _set(a, "policy.head.fc1.bias", a["policy.head.fc1.bias"][:1]),
                      "policy.head.fc1.bias is float32 (1,);"),
    "vocabulary": (lambda a, m: m["vocab"].pop(), "encoder.embedding.weight is float32 ("),
    "config J": (lambda a, m: _set(m["config"], "J", 3), "predictor.fc1.weight is float32 (512, 112);"),
    "dtype": (lambda a, m: _set(a, "policy.head.fc2.bias", np.zeros(6, np.int64)),
              "policy.head.fc2.bias is int64 (6,);"),
    "NaN weight": (lambda a, m: _nan(a, "policy.lstm.weight_hh"), "policy.lstm.weight_hh holds NaN or infinite values"),
    "infinite bias": (lambda a, m: _nan(a, "predictor.fc3.bias", np.inf),
                      "predictor.fc3.bias holds NaN or infinite values"),
    "NaN in the environment model": (lambda a, m: _nan(a, "lookahead.env_model.transition.fc2.weight"),
                                     "lookahead.env_model.transition.fc2.weight holds NaN or infinite values"),
    "object array": (lambda a, m: _set(a, "policy.head.fc2.bias", np.array([None] * 6, dtype=object)),
                     "not an export of rpa.py (Object arrays cannot be loaded when allow_pickle=False)"),
    "meta progress": (lambda a, m: _set(m["config"], "progress", 1), "__meta__ lacks or has a bad config"),
    "progress without its head": (lambda a, m: _set(m["config"], "progress", True),
                                  "4 missing and 0 unexpected key(s) for a rpa model, e.g. progress.fc1.bias"),
}


@pytest.fixture(scope="module")
def good_export(synth, tmp_path_factory):
    _, world, _, vocab = synth
    path = tmp_path_factory.mktemp("export") / "good.npz"
    make("rpa", vocab, world.feature_dim, path)
    return path


def refusals(good, tmp_path):
    """(case, path, message) of every bad file: edited exports, then files that are no .npz at all."""
    for case, (edit, msg) in BAD.items():
        path = tmp_path / ("%s.npz" % case.replace(" ", "_"))
        rewrite(good, path, edit)
        yield case, path, msg
    (tmp_path / "pickle.npz").write_bytes(pickle.dumps({"__meta__": "{}"}))
    yield "pickle", tmp_path / "pickle.npz", "not an export of rpa.py (File is not a zip file)"
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 not really a zip")
    yield "junk", tmp_path / "junk.npz", "not an export of rpa.py (File is not a zip file)"
    np.save(tmp_path / "one.npy", np.zeros(3, np.float32))
    yield "npy", tmp_path / "one.npy", "not an export of rpa.py (File is not a zip file)"
    with zipfile.ZipFile(tmp_path / "text.npz", "w") as z:
        z.writestr("__meta__.npy", "not an array")
    yield "no .npy header", tmp_path / "text.npz", "not an export of rpa.py (the magic string is not correct"
    with zipfile.ZipFile(tmp_path / "claims.npz", "w") as z, zipfile.ZipFile(good) as export:
        header = io.BytesIO()
        np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False, "shape": (10 ** 12,)})
        for n in export.namelist():
            z.writestr(n, header.getvalue() + b"\0" * 64 if n == "encoder.embedding.weight.npy" else export.read(n))
    yield "a claimed shape", tmp_path / "claims.npz", "encoder.embedding.weight.npy claims shape (1000000000000,)"
    data = tmp_path / "truncated.npz"
    data.write_bytes(good.read_bytes())
    with zipfile.ZipFile(data) as z:
        info = z.getinfo("predictor.fc1.weight.npy")  # (512, 112): its headers come whole in the first 4 kB read
    raw = bytearray(data.read_bytes())
    name_len, extra_len = struct.unpack("<HH", raw[info.header_offset + 26: info.header_offset + 30])
    raw[info.header_offset + 30 + name_len + extra_len + 100000] ^= 0xFF  # a weight's byte flipped: a bad CRC
    data.write_bytes(bytes(raw))
    yield "damaged data", data, "not an export of rpa.py (Bad CRC-32"
    yield "absent", tmp_path / "absent.npz", "absent.npz: no such file"


def test_an_export_older_than_the_progress_head_loads(good_export, tmp_path):
    """A config without the field progress (an export written before Config.progress) is read as progress false."""
    rewrite(good_export, tmp_path / "old.npz", lambda a, m: m["config"].pop("progress"))
    params, meta = N.load_export(str(tmp_path / "old.npz"))
    assert "progress" not in meta["config"] and "progress" not in params and "predictor" in params


def test_refusals_in_process(good_export, tmp_path):
    N.load_export(str(good_export))  # the unedited export loads
    for case, path, msg in refusals(good_export, tmp_path):
        with pytest.raises(E.DataError) as err:
            N.load_export(str(path))
        assert msg in str(err.value), case


def test_a_zip_bomb_is_refused_unread(tmp_path, monkeypatch):
    """An .npz whose zip directory claims more than any export (compressed zeros): refused before np.load."""
    np.savez_compressed(tmp_path / "bomb.npz", x=np.zeros(10 ** 6, np.float32))
    monkeypatch.setattr(E, "MAX_MODEL_BYTES", 10 ** 5)  # the real limit, 4 GB, scaled down: the file is 1 kB
    with pytest.raises(E.DataError, match="claims 0.0 GB of arrays, more than any file of this kind"):
        N.load_export(str(tmp_path / "bomb.npz"))


def test_refusals_from_the_cli(good_export, synth, tmp_path):
    for case, path, msg in refusals(good_export, tmp_path):
        out = tmp_path / "results.json"
        cli = subprocess.run([sys.executable, os.path.join(ROOT, "infer_numpy.py"), str(path), "--split", "val_seen",
                              "--data-dir", synth[0], "--out", str(out)], capture_output=True, text=True)
        assert cli.returncode == 2 and cli.stdout == "", case
        lines = cli.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and msg in lines[0], (case, cli.stderr)
        assert not out.exists(), case


# ----------------------------------------------------------------------------------------------------------
# The NumPy rollout's forward mask


def test_forward_is_never_taken_where_it_is_not_available_in_numpy(synth, tmp_path):
    """Planted bug caught: the forward mask removed in infer_numpy.rollout (parity alone would not, when
    rpa.py loses it too)."""
    d, world, eps, vocab = conftest.load_synthetic(synth[0])  # by split, as conftest's synth (this file's is not)
    cfg = smoke(d, max_steps=12)
    for kind in ("rl", "rpa"):
        model = forward_loving(agent(vocab, cfg, kind == "rpa"))
        ckpt = dict(phase=kind, model=model.state_dict(), config=dataclasses.asdict(cfg), vocab=vocab,
                    feature_dim=E.GEOMETRY_DIM, iteration=0)
        R.export(ckpt, str(tmp_path / (kind + ".npz")))
        params, meta = N.load_export(str(tmp_path / (kind + ".npz")))
        env = E.R2RBatch(world, eps["val_seen"], 9, max_steps=cfg.max_steps)
        obs, seen = recorded(env, np.arange(len(eps["val_seen"])))
        logits, actions = N.rollout(params, meta["config"], env, obs)
        can = np.stack([o["can_forward"] for o in seen[: len(actions)]])
        live = ~np.stack([o["ended"] for o in seen[: len(actions)]])
        assert (live & ~can).sum() >= 3
        assert not ((actions == E.FORWARD) & ~can).any()
        assert ((actions == E.FORWARD) == (live & can)).all()
        assert (logits[..., E.FORWARD][~can] < -1e8).all()


# ----------------------------------------------------------------------------------------------------------
# support/parity.py: where the two implementations' trajectories part, a tie or a difference


def test_parity_names_the_step_where_trajectories_part_and_its_gap(synth, tmp_path):
    """support/parity.py on a model whose left and right logits tie at every step (the head's last rows equal) and
    "PyTorch" trajectories made from NumPy's: one that takes the other turn where NumPy turned (a tie: a gap within
    TIE_TOL, the other turn named), one that turns left where NumPy did something else (a difference: the gap is
    NumPy's logit of its action minus that of left, measured here), the rest identical (not listed); the CLI, run
    with `import torch` failing, writes the same JSON on stdout. Planted bugs caught: the state a step late
    (states[k + 1]: no action gives the pose); the gap of NumPy's action against itself (0 where it is not a tie)."""
    d, world, _, vocab = synth
    _, episodes, _ = E.load(d, "val_seen", vocab=vocab)
    n, tied = len(episodes), str(tmp_path / "tied.npz")
    for seed in range(20):  # the first random agent that, tied, both turns and does something else
        _, ckpt = bench_infer.random_agent(vocab, world.feature_dim, "smoke", "rl", seed, spread=3.0, stop_bias=1.0)
        params, meta = bench_infer.exported(ckpt, str(tmp_path / "m.npz"))
        with np.load(tmp_path / "m.npz") as z:
            flat = dict(z)
        fc = "policy.head.fc%d." % len(params["policy"]["head"])
        for k in ("weight", "bias"):  # left's row for right's: the two logits tie
            flat[fc + k][E.RIGHT] = flat[fc + k][E.LEFT]
        np.savez(tied, **flat)
        params, meta = N.load_export(tied)
        cfg = meta["config"]
        env = E.R2RBatch(world, episodes, 100, max_steps=cfg["max_steps"])
        logits, actions = N.rollout(params, cfg, env, env.reset(np.arange(n)))
        mine = env.trajectories()
        turns = [(k, b) for k in range(len(actions)) for b in range(n)
                 if actions[k, b] in (E.LEFT, E.RIGHT) and len(mine[b]["trajectory"]) > k + 1]
        others = [(k, b) for k in range(len(actions)) for b in range(n) if actions[k, b] not in (E.LEFT, E.RIGHT)
                  and len(mine[b]["trajectory"]) > k + 1 and turns and b != turns[0][1]]
        if turns and others:
            break
    assert turns and others
    pytorch = json.loads(json.dumps(mine))
    for (k, b), a in ((turns[0], E.LEFT + E.RIGHT - actions[turns[0]]), (others[0], E.LEFT)):
        vp, view = (x[b] for x in env.history[k])
        p = world.pose(*divmod(int(world.transition[vp * E.N_VIEWS + view, a]), E.N_VIEWS))
        pytorch[b]["trajectory"] = mine[b]["trajectory"][: k + 1] + [p, p]  # the other action, then stop
    numpy_ = {r["instr_id"]: r["trajectory"] for r in mine}
    res = parity.compare(params, cfg, world, episodes, {r["instr_id"]: r["trajectory"] for r in pytorch}, numpy_, 100)
    (kt, bt), (ko, bo) = turns[0], others[0]
    tie, diff = sorted(res["differ"], key=lambda x: x["instr_id"] != mine[bt]["instr_id"])
    assert res["episodes"] == n and len(res["differ"]) == 2
    assert (tie["instr_id"], tie["step"], tie["numpy"], tie["pytorch"]) == (
        mine[bt]["instr_id"], kt, E.ACTIONS[actions[kt, bt]], [E.ACTIONS[E.LEFT + E.RIGHT - actions[kt, bt]]])
    assert 0 <= tie["gap"] <= report.TIE_TOL
    assert (diff["instr_id"], diff["step"], diff["numpy"], diff["pytorch"]) == (
        mine[bo]["instr_id"], ko, E.ACTIONS[actions[ko, bo]], ["left"])
    assert diff["gap"] == pytest.approx(float(logits[ko, bo, actions[ko, bo]] - logits[ko, bo, E.LEFT]), abs=1e-6)
    assert diff["gap"] > 1e-2 and diff["logits"] == logits[ko, bo].tolist()

    pt_file, np_file = tmp_path / "pt.json", tmp_path / "np.json"
    pt_file.write_text(json.dumps(pytorch))
    np_file.write_text(json.dumps(mine))
    cli = subprocess.run([sys.executable, "-c", NO_TORCH_MODULE, "support.parity", tied, "--split", "val_seen",
                          "--data-dir", d, "--pytorch", str(pt_file), "--numpy", str(np_file)],
                         cwd=ROOT, capture_output=True, text=True)
    assert cli.returncode == 0, cli.stderr
    assert json.loads(cli.stdout) == dict(json.loads(json.dumps(res)), split="val_seen")
    assert "2 of %d trajectories differ" % n in cli.stderr
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(mine[1:]))  # one episode short
    for args, msg in (([np_file.name.replace("np", "none")], "cannot read"), ([str(bad)], "different instructions"),
                      ([str(np_file), "--out", tied], "refusing")):
        cli = subprocess.run([sys.executable, "-m", "support.parity", tied, "--split", "val_seen", "--data-dir", d,
                              "--pytorch", str(pt_file), "--numpy", *args], cwd=ROOT, capture_output=True, text=True)
        lines = cli.stderr.strip().splitlines()
        assert (cli.returncode, len(lines)) == (2, 1) and msg in lines[0], (args, cli.stderr)


# ----------------------------------------------------------------------------------------------------------
# rpa.py export: what infer_numpy.py runs is written (the progress head), what it cannot run is refused


@pytest.mark.parametrize("phase", ["rl", "rpa"])
def test_export_writes_a_progress_head(phase, tmp_path):
    """rpa.py export of an rl or rpa checkpoint with a progress head (Config.progress) writes it, and infer_numpy.py
    loads it whole, the head under its state_dict key (the parity tests run it). Planted bug caught: progress left in
    runs.NOT_IN_NUMPY (the export refused)."""
    cfg, F = rpa.make_config("smoke", progress=True), 16
    vocab = ["<pad>", "<unk>", "<eos>"] + ["w%d" % i for i in range(20)]
    agent = rpa.Agent(len(vocab), F, cfg, rpa=phase == "rpa")
    ckpt, out = str(tmp_path / "c.pt"), tmp_path / "c.npz"
    R.save_checkpoint(ckpt, phase=phase, model=agent.state_dict(), config=dataclasses.asdict(cfg), iteration=0,
                      vocab=vocab, feature_dim=F, notes={})
    assert rpa.main(["export", ckpt, str(out)]) == 0
    params, meta = N.load_export(str(out))
    assert meta["config"]["progress"] and set(params["progress"]) == {"fc1", "fc2"}
    np.testing.assert_array_equal(params["progress"]["fc2"]["weight"], agent.progress.fc2.weight.detach().numpy())


def test_export_refuses_a_language_environment_model(tmp_path, capsys):
    """infer_numpy.py has no language environment model: rpa.py export says so in one line, exit 2, and writes
    nothing. Planted bug caught: the check removed (an .npz that infer_numpy.py cannot run is written)."""
    cfg, F = rpa.make_config("smoke", env_language=True), 16
    vocab = ["<pad>", "<unk>", "<eos>"] + ["w%d" % i for i in range(20)]
    agent = rpa.Agent(len(vocab), F, cfg, rpa=True)
    ckpt, out = str(tmp_path / "rpa.pt"), tmp_path / "rpa.npz"
    R.save_checkpoint(ckpt, phase="rpa", model=agent.state_dict(), config=dataclasses.asdict(cfg), iteration=0,
                      vocab=vocab, feature_dim=F, notes={})
    assert rpa.main(["export", ckpt, str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "env_language" in err[0] and err[0].startswith("error:")
    assert not out.exists() and not list(tmp_path.glob("*.tmp*"))

"""Reliability: bit-identical reruns, resume after SIGKILL, nothing a user has overwritten or mixed up, every
mistake one line and exit 2, no output inside what a command reads, and no silent skip of the real-data tests
(docs/reliability.md lists what each test covers).

The runs train on the synthetic data directory of conftest.py, so that every phase takes seconds. A check
that is about a process (a lock, a signal, a closed pipe, what reaches stderr) runs a real one; the others
call the CLI's main() in this process, which answers the same way without paying for torch's import.
"""
import base64
import hashlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import conftest
import env_r2r as E
import infer_numpy as N
import rpa
from support import bench, r2r_tools
from support import runs as R

ROOT = conftest.ROOT


def cli(*args, check=None, script="rpa.py", **kw):
    p = subprocess.run(conftest.command(script, *args), capture_output=True, text=True, cwd=ROOT, **kw)
    if check is not None:
        assert p.returncode == check, p.stderr[-2000:]
    return p


def main_error(main, argv, capsys):
    """Run a CLI's main() in this process: it must answer one line "error: ..." on stderr and exit 2."""
    capsys.readouterr()
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:  # argparse's usage errors
        rc = e.code
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if x.strip() and not x.startswith("\r")]
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("error: "), (rc, err)
    return lines[0]


def files_of(folder):
    """{name: bytes} of every file under folder: what a refused command must leave as it found it (but for the
    run folder's .lock, which names the process that last owned the folder)."""
    out = {}
    for root, _, names in os.walk(folder):
        for n in (n for n in names if n != ".lock"):
            with open(os.path.join(root, n), "rb") as f:
                out[os.path.relpath(os.path.join(root, n), folder)] = f.read()
    return out


def smoke(synth_dir, **kw):
    return rpa.make_config("smoke", data_dir=synth_dir, batch_size=4, iters=6, env_iters=6, val_every=3,
                           ckpt_every=2, **kw)


def same_checkpoint(a, b):
    ca, cb = R.load_checkpoint(a, rpa.Config), R.load_checkpoint(b, rpa.Config)
    assert ca["model"].keys() == cb["model"].keys()
    for k in ca["model"]:
        assert torch.equal(ca["model"][k], cb["model"][k]), k
    assert ca["iteration"] == cb["iteration"] and ca["notes"] == cb["notes"]
    return ca


def run_phase(cfg, phase, out, init=None, envmodel=None):
    world, eps, vocab = R.load_splits(cfg, ["train", "val_seen", "val_unseen"])
    val = {k: eps[k] for k in ("val_seen", "val_unseen")}
    if phase == "envmodel":
        return rpa.train_envmodel(cfg, world, eps["train"], val, vocab, out, quiet=True)
    return rpa.train_policy(cfg, phase, world, eps["train"], val, vocab, out, init, envmodel, quiet=True)


# ----------------------------------------------------------------------------------------------------------
# Determinism


def test_every_phase_reruns_bit_identically(synth_dir, tmp_path):
    cfg = smoke(synth_dir)
    for rep in ("a", "b"):
        d = tmp_path / rep
        for phase in ("xe", "rl", "envmodel"):
            run_phase(cfg, phase, str(d / phase))
        run_phase(cfg, "rpa", str(d / "rpa"), init=str(d / "rl" / "best.pt"), envmodel=str(d / "envmodel" / "last.pt"))
    for phase in ("xe", "rl", "envmodel", "rpa"):
        same_checkpoint(str(tmp_path / "a" / phase / "last.pt"), str(tmp_path / "b" / phase / "last.pt"))
        assert (tmp_path / "a" / phase / "log.jsonl").read_text() == (tmp_path / "b" / phase / "log.jsonl").read_text()


def test_another_seed_gives_another_run(synth_dir, tmp_path):
    run_phase(smoke(synth_dir, seed=0), "xe", str(tmp_path / "s0"))
    run_phase(smoke(synth_dir, seed=1), "xe", str(tmp_path / "s1"))
    a = R.load_checkpoint(str(tmp_path / "s0" / "last.pt"), rpa.Config)["model"]
    b = R.load_checkpoint(str(tmp_path / "s1" / "last.pt"), rpa.Config)["model"]
    assert not torch.equal(a["policy.head.fc2.weight"], b["policy.head.fc2.weight"])


# ----------------------------------------------------------------------------------------------------------
# Resume after a real SIGKILL of a real process


def test_resume_after_sigkill_ends_as_an_uninterrupted_run(synth_dir, tmp_path, capsys):
    flags = ["train", "--phase", "rl", "--preset", "smoke", "--data-dir", synth_dir, "--batch-size", "4",
             "--iters", "80", "--ckpt-every", "2", "--val-every", "40", "--quiet"]
    killed = str(tmp_path / "killed")
    proc = subprocess.Popen([sys.executable, os.path.join(ROOT, "rpa.py"), *flags, "--out", killed], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    last, deadline = os.path.join(killed, "last.pt"), time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if os.path.isfile(last) and R.load_checkpoint(last, rpa.Config)["iteration"] >= 10:
            break
        time.sleep(0.05)
    assert proc.poll() is None, "the run ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    it = R.load_checkpoint(last, rpa.Config)["iteration"]
    assert 10 <= it < 80
    main_error(rpa.main, [*flags, "--out", killed], capsys)  # without --resume: refused, nothing lost
    assert R.load_checkpoint(last, rpa.Config)["iteration"] == it
    whole_run = subprocess.Popen(conftest.command("rpa.py", *flags, "--out", tmp_path / "whole"), cwd=ROOT,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # beside the resumed run
    done = cli(*flags, "--out", killed, "--resume", check=0)
    whole_out, whole_err = whole_run.communicate(timeout=300)
    assert whole_run.returncode == 0, whole_err[-2000:]
    whole = same_checkpoint(os.path.join(killed, "last.pt"), str(tmp_path / "whole" / "last.pt"))
    assert whole["iteration"] == 80
    same_checkpoint(os.path.join(killed, "best.pt"), str(tmp_path / "whole" / "best.pt"))
    assert (tmp_path / "whole" / "log.jsonl").read_text() == open(os.path.join(killed, "log.jsonl")).read()
    assert done.stdout.splitlines()[-1] == whole_out.splitlines()[-1]  # the same final metrics


# ----------------------------------------------------------------------------------------------------------
# Checkpoints: corrupt, untrusted, of another phase


def test_a_truncated_checkpoint_is_refused_with_one_line(synth_dir, tmp_path, capsys):
    run_phase(smoke(synth_dir), "xe", str(tmp_path / "xe"))
    good = tmp_path / "xe" / "last.pt"
    bad = tmp_path / "bad.pt"
    bad.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(E.DataError, match="bad.pt"):
        R.load_checkpoint(str(bad), rpa.Config)
    main_error(rpa.main, ["eval", bad, "--data-dir", synth_dir], capsys)


def test_a_failed_write_keeps_the_previous_checkpoint(tmp_path):
    path = str(tmp_path / "last.pt")
    R.save_checkpoint(path, phase="xe", model={"w": torch.ones(2)})

    def boom(f):
        f.write(b"half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        E.atomic_save(path, boom)
    assert torch.equal(torch.load(path, weights_only=True)["model"]["w"], torch.ones(2))
    assert os.listdir(tmp_path) == ["last.pt"]  # no temp file left behind


class Evil:
    def __reduce__(self):
        return (os.system, ("touch %s" % os.environ["EVIL_MARK"],))


def test_a_checkpoint_carrying_a_pickled_object_is_refused_not_executed(tmp_path, monkeypatch):
    mark = tmp_path / "executed"
    monkeypatch.setenv("EVIL_MARK", str(mark))
    path = str(tmp_path / "evil.pt")
    torch.save({"phase": "xe", "model": {}, "payload": Evil()}, path)
    with pytest.raises(E.DataError, match="cannot be loaded safely"):
        R.load_checkpoint(path, rpa.Config)
    assert not mark.exists()


def test_checkpoints_of_another_phase_vocabulary_or_feature_dimension_are_refused(synth_dir, tmp_path, capsys):
    cfg = smoke(synth_dir)
    run_phase(cfg, "xe", str(tmp_path / "xe"))
    xe = str(tmp_path / "xe" / "last.pt")
    base = ["train", "--preset", "smoke", "--data-dir", synth_dir, "--quiet"]
    err = main_error(rpa.main, [*base, "--phase", "rpa", "--init", xe, "--envmodel", xe, "--out", tmp_path / "r1"],
                     capsys)
    assert "expected envmodel" in err and not (tmp_path / "r1").exists()
    err = main_error(rpa.main, [*base, "--phase", "rpa", "--init", xe, "--out", tmp_path / "r2"], capsys)
    assert "--envmodel" in err
    ckpt = R.load_checkpoint(xe, rpa.Config)
    other = str(tmp_path / "other_vocab.pt")
    R.save_checkpoint(other, **{**ckpt, "vocab": ckpt["vocab"] + ["zebra"]})
    err = main_error(rpa.main, [*base, "--phase", "rl", "--init", other, "--out", tmp_path / "r3"], capsys)
    assert "vocabulary" in err and not (tmp_path / "r3").exists()
    missing = "resnet:" + str(tmp_path / "missing.tsv")
    err = main_error(rpa.main, ["eval", xe, "--data-dir", synth_dir, "--features", missing], capsys)
    assert "ResNet" in err
    main_error(rpa.main, ["export", tmp_path / "xe" / "log.jsonl", tmp_path / "x.npz"], capsys)
    assert not (tmp_path / "x.npz").exists()


# ----------------------------------------------------------------------------------------------------------
# Bad configuration and numerical faults


@pytest.mark.parametrize("flags, says", [
    (["--preset", "huge"], "unknown preset"),
    (["--bogus", "1"], "unrecognized arguments"),
    (["--lr", "-1"], "--lr"),
    (["--J", "6"], "--J"),
    (["--depth", "0"], "--depth"),
    (["--reward", "money"], "--reward"),
    (["--env-residual", "maybe"], "env-residual"),
])
def test_bad_config_values_get_one_line_and_exit_2(flags, says, synth_dir, tmp_path, capsys):
    out = tmp_path / "run"
    line = main_error(rpa.main, ["train", "--phase", "xe", "--out", out, "--data-dir", synth_dir, "--preset", "smoke",
                                 *flags], capsys)
    assert says in line
    assert not out.exists()


def test_an_empty_split_is_refused(synth_dir, tmp_path, capsys):
    with open(os.path.join(synth_dir, "R2R_val_unseen.json"), "w") as f:
        json.dump([], f)
    main_error(r2r_tools.main, ["--data-dir", synth_dir, "eval", "--agent", "stop", "--split", "val_unseen"], capsys)
    out = tmp_path / "run"
    main_error(rpa.main, ["train", "--phase", "xe", "--preset", "smoke", "--data-dir", synth_dir, "--out", out], capsys)
    assert not out.exists()


def test_a_non_finite_loss_stops_the_run_and_keeps_the_last_good_checkpoint(synth_dir, tmp_path, monkeypatch):
    cfg = smoke(synth_dir)
    real = rpa.losses

    def poisoned(cfg, roll, iteration, rl, model=None):
        loss, terms = real(cfg, roll, iteration, rl, model)
        if iteration == 4:  # the fifth iteration
            return loss * float("nan"), {**terms, "xe": float("nan")}
        return loss, terms

    monkeypatch.setattr(rpa, "losses", poisoned)
    with pytest.raises(E.DataError, match=r"iteration 5: non-finite loss \(xe=nan"):
        run_phase(cfg, "xe", str(tmp_path / "xe"))
    assert R.load_checkpoint(str(tmp_path / "xe" / "last.pt"), rpa.Config)["iteration"] == 4


# ----------------------------------------------------------------------------------------------------------
# The simulator on random graphs (property-based)


@st.composite
def graphs(draw):
    n = draw(st.integers(2, 9))
    pos = draw(st.lists(st.tuples(*[st.floats(-10, 10, allow_nan=False)] * 2, st.floats(0, 3, allow_nan=False)),
                        min_size=n, max_size=n, unique_by=lambda p: (round(p[0], 3), round(p[1], 3))))
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    edges = draw(st.lists(st.sampled_from(pairs), unique=True, max_size=len(pairs))) if pairs else []
    excluded = draw(st.sets(st.integers(0, n - 1), max_size=n // 3))
    actions = draw(st.lists(st.integers(0, E.N_ACTIONS - 1), min_size=1, max_size=30))
    return pos, edges, excluded, actions


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(g=graphs())
def test_any_action_sequence_stays_on_the_graph_and_metrics_stay_in_range(g, tmp_path_factory):
    pos, edges, excluded, actions = g
    root = tmp_path_factory.mktemp("g")
    ids = ["v%d" % i for i in range(len(pos))]
    adj = {(i, j) for i, j in edges} | {(j, i) for i, j in edges}
    items = [{"image_id": ids[i], "pose": [1, 0, 0, p[0], 0, 1, 0, p[1], 0, 0, 1, p[2], 0, 0, 0, 1],
              "included": i not in excluded, "visible": [(i, j) in adj for j in range(len(pos))],
              "unobstructed": [(i, j) in adj for j in range(len(pos))], "height": 1.5} for i, p in enumerate(pos)]
    os.makedirs(root / "connectivity")
    (root / "connectivity" / "g_connectivity.json").write_text(json.dumps(items))
    world = E.World(str(root), ["g"], "none")
    included = [i for i in range(len(pos)) if i not in excluded]
    start = world.vp("g", ids[included[0]])
    reach = np.flatnonzero(np.isfinite(world.distance(np.full(len(world.vp_ids), start), np.arange(len(world.vp_ids)))))
    goal = int(reach[-1])
    ep = E.Episodes.__new__(E.Episodes)  # one hand-made episode over this graph
    ep.instr_ids, ep.scans, ep.instructions, ep.paths = ["1_0"], ["g"], ["go"], [[start, goal]]
    ep.start, ep.goal, ep.heading = np.array([start]), np.array([goal]), np.array([0.0])
    ep.instr, ep.instr_len, ep.by_id = np.array([[E.EOS]]), np.array([1]), {"1_0": 0}
    env = E.R2RBatch(world, ep, 1, max_steps=len(actions))
    obs = env.reset([0])
    for a in actions:
        before = obs["vp"][0]
        obs = env.step([a])
        after = obs["vp"][0]
        assert after == before or world.is_edge(np.array([before]), np.array([after]))[0]
        assert obs["view"][0] in range(E.N_VIEWS)
    m, _ = E.score(world, ep, env.trajectories())
    assert 0 <= m["SPL"] <= m["SR"] <= m["OSR"] <= 1
    assert 0 <= m["nDTW"] <= 1 and 0 <= m["SDTW"] <= m["nDTW"] and 0 <= m["CLS"] <= 1
    assert m["TL"] >= 0 and m["NE"] >= 0


# ----------------------------------------------------------------------------------------------------------
# Nothing a user has is overwritten or mixed up: each data-loss case with real processes


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """A synthetic data directory, a finished xe run and an envmodel run trained by rpa.main (the CLI's flags),
    and an export of the xe model. Tests copy what they would change."""
    root = tmp_path_factory.mktemp("runs")
    data = conftest.write_synthetic(root / "r2r")
    flags = ["--preset", "smoke", "--data-dir", data, "--batch-size", "4", "--ckpt-every", "2", "--val-every", "2",
             "--quiet"]  # the smoke preset's budgets (iters 4, env_iters 4): each phase refuses the other's flag
    for phase in ("xe", "envmodel"):
        assert rpa.main(["train", "--phase", phase, "--out", str(root / phase), *flags]) == 0
    assert rpa.main(["export", str(root / "xe" / "last.pt"), str(root / "xe.npz")]) == 0
    return {"data": data, "flags": flags, "xe": str(root / "xe"), "envmodel": str(root / "envmodel"),
            "npz": str(root / "xe.npz")}


def test_an_output_that_is_one_of_the_inputs_is_refused(runs, tmp_path, capsys):
    ckpt, npz = str(tmp_path / "x.pt"), str(tmp_path / "x.npz")
    shutil.copy(os.path.join(runs["xe"], "last.pt"), ckpt)
    shutil.copy(runs["npz"], npz)
    os.symlink(ckpt, str(tmp_path / "link.pt"))
    before = files_of(tmp_path)
    main_error(rpa.main, ["export", ckpt, ckpt], capsys)
    main_error(rpa.main, ["eval", ckpt, "--out", ckpt, "--data-dir", runs["data"]], capsys)
    assert "is an input" in main_error(rpa.main, ["export", ckpt, tmp_path / "link.pt"], capsys)  # the same file
    assert "is an input" in main_error(N.main, [npz, "--out", npz, "--data-dir", runs["data"]], capsys)
    assert files_of(tmp_path) == before
    data = files_of(runs["data"])
    task = os.path.join(runs["data"], "R2R_val_seen.json")
    main_error(r2r_tools.main, ["--data-dir", runs["data"], "eval", "--split", "val_seen", "--out", task], capsys)
    assert files_of(runs["data"]) == data


def test_resume_without_last_pt_is_refused_and_keeps_the_log(runs, tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "log.jsonl").write_text('{"iteration": 1, "xe": 2.0}\n')
    before = files_of(out)
    err = main_error(rpa.main, ["train", "--phase", "xe", "--out", out, "--resume", *runs["flags"]], capsys)
    assert "no %s" % (out / "last.pt") in err
    assert files_of(out) == before


def log_iterations(out):
    """The iterations of out/log.jsonl, in order (a run may be writing its last line as we read)."""
    with open(os.path.join(out, "log.jsonl")) as f:
        lines = f.read().split("\n")
    return [json.loads(x)["iteration"] for x in lines[:-1]]  # the text after the last newline: not a row yet


def wait_for_rows(proc, out, n, deadline=1800):
    """Wait until the run has written n log rows, however loaded the machine: the deadline is a safety net
    against a run that hangs, not a speed the test asks for."""
    end = time.time() + deadline
    while time.time() < end and proc.poll() is None:
        if os.path.isfile(os.path.join(out, "log.jsonl")) and len(log_iterations(out)) >= n:
            return
        time.sleep(0.05)
    raise AssertionError("the run wrote no %d log rows (exit %s)" % (n, proc.poll()))


def exit_after_sigint(proc, out, timeout=180):
    """SIGINT to a training run, then its exit code. A run still alive after `timeout` fails the test with what
    it was doing: its log rows (did it train on?) and every thread's Python stack, which PYTHONFAULTHANDLER
    (set by the caller) dumps on SIGABRT."""
    proc.send_signal(signal.SIGINT)
    try:
        return proc.wait(timeout)  # generous: CI machines can be loaded
    except subprocess.TimeoutExpired:
        rows = len(log_iterations(out))
        proc.send_signal(signal.SIGABRT)
        proc.wait(60)
        raise AssertionError("still running %d s after SIGINT, %d log rows; its stderr:\n%s"
                             % (timeout, rows, proc.stderr.read()[-8000:])) from None


def test_a_second_training_into_a_busy_folder_is_refused_and_ctrl_c_leaves_it_resumable(runs, tmp_path, capsys):
    out = str(tmp_path / "run")
    flags = ["train", "--phase", "xe", "--out", out, *runs["flags"], "--iters", "100000", "--val-every", "100000",
             "--ckpt-every", "20"]

    def start(*extra):
        # SIGINT with its default action, as Ctrl-C finds it: a test run started in the background (`cmd &`,
        # nohup) inherits SIGINT ignored, and Python then leaves it ignored, so the run would train on
        return subprocess.Popen([sys.executable, os.path.join(ROOT, "rpa.py"), *flags, *extra], cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                env=dict(os.environ, PYTHONFAULTHANDLER="1"),
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))

    first = start()
    try:
        wait_for_rows(first, out, 5)  # the first run owns the folder; no checkpoint yet needed
        second = main_error(rpa.main, flags, capsys)  # in this process: the lock is the first's, a real one
        assert "in use by another run (process %d)" % first.pid in second
        wait_for_rows(first, out, 45)  # past a checkpoint
        assert exit_after_sigint(first, out) == 130
    finally:
        first.kill()
    err = first.stderr.read()
    assert err.startswith("error: interrupted") and len(err.splitlines()) == 1, err
    rows = log_iterations(out)
    assert rows == list(range(1, len(rows) + 1))  # one run's rows, in order
    last = R.load_checkpoint(os.path.join(out, "last.pt"), rpa.Config)["iteration"]
    assert last >= 40 and last % 20 == 0
    again = start("--resume")  # the lock went with the interrupted process; the run continues from last.pt
    try:
        wait_for_rows(again, out, len(rows) + 10)
        assert exit_after_sigint(again, out) == 130
    finally:
        again.kill()
    rows = log_iterations(out)
    assert rows == list(range(1, len(rows) + 1)) and len(rows) > last + 10


def test_resuming_with_another_phase_is_refused(runs, tmp_path, capsys):
    out = str(tmp_path / "xe")
    shutil.copytree(runs["xe"], out)
    before = files_of(out)
    err = main_error(rpa.main, ["train", "--phase", "rl", "--out", out, "--resume", *runs["flags"]], capsys)
    assert "--phase xe run" in err
    assert files_of(out) == before


def test_non_finite_numbers_are_refused_and_never_saved(runs, tmp_path, capsys):
    run = str(tmp_path / "xe")
    shutil.copytree(runs["xe"], run)
    before = files_of(run)
    err = main_error(rpa.main, ["train", "--phase", "xe", "--out", run, "--resume", *runs["flags"], "--lr", "inf"],
                     capsys)
    assert "--lr inf: not a finite number" in err and files_of(run) == before
    out = tmp_path / "inf"
    for flags, says in ((["--lr", "1e39"], "--lr 1e+39 is out of range (1e-12 to 1)"),
                        (["--lr", "2"], "--lr 2.0 is out of range"),
                        (["--reward-loss-weight", "nan"], "--reward-loss-weight nan: not a finite number"),
                        (["--reward-loss-weight", "3.4e38"], "--reward-loss-weight 3.4e+38 is out of range (0 to")):
        assert says in main_error(rpa.main, ["train", "--phase", "rl", "--out", out, *runs["flags"], *flags], capsys)
        assert not out.exists()


def test_non_finite_weights_after_a_step_are_never_saved(synth_dir, tmp_path, monkeypatch):
    real_step, steps = torch.optim.Adam.step, []

    def step(self, *args, **kw):
        out = real_step(self, *args, **kw)
        steps.append(1)
        if len(steps) == 5:  # the fifth iteration's step leaves one weight infinite
            self.param_groups[0]["params"][0].data[0].fill_(float("inf"))
        return out

    monkeypatch.setattr(torch.optim.Adam, "step", step)
    with pytest.raises(E.DataError, match="iteration 5: the optimizer step left 1 weight tensor"):
        run_phase(smoke(synth_dir), "xe", str(tmp_path / "xe"))
    assert R.load_checkpoint(str(tmp_path / "xe" / "last.pt"), rpa.Config)["iteration"] == 4  # loads: every weight finite


def test_a_torn_last_log_line_is_dropped_on_resume_and_a_damaged_one_refused(runs, tmp_path, capsys):
    out = str(tmp_path / "xe")
    shutil.copytree(runs["xe"], out)
    log = os.path.join(out, "log.jsonl")
    with open(log) as f:
        good = f.read()
    with open(log, "a") as f:
        f.write('{"iteration": 5, "xe": 1.2')  # a kill in the middle of a row
    assert rpa.main(["train", "--phase", "xe", "--out", out, "--resume", *runs["flags"]]) == 0
    with open(log) as f:
        assert f.read() == good
    with open(log, "w") as f:
        f.write(good.replace("\n", "\nnot a row\n", 1))
    before = files_of(out)
    assert "line 2, is not a row" in main_error(rpa.main, ["train", "--phase", "xe", "--out", out, "--resume",
                                                           *runs["flags"]], capsys)
    assert files_of(out) == before


def test_two_checkpoints_that_would_write_the_same_file_are_refused(runs, tmp_path, capsys):
    other = tmp_path / "elsewhere" / "xe"
    shutil.copytree(runs["xe"], str(other))
    line = main_error(rpa.main, ["eval", os.path.join(runs["xe"], "last.pt"), str(other / "last.pt"), "--data-dir",
                                 runs["data"], "--out-dir", tmp_path / "eval"], capsys)
    assert "would write" in line and not (tmp_path / "eval").exists()
    main_error(rpa.main, ["eval", os.path.join(runs["xe"], "last.pt"), "--out", tmp_path / "a.json", "--out-dir",
                          tmp_path / "eval"], capsys)


# ----------------------------------------------------------------------------------------------------------
# One line and exit 2, never a traceback


def edited_checkpoint(runs, tmp_path, edit):
    ckpt = torch.load(os.path.join(runs["xe"], "last.pt"), weights_only=True)
    edit(ckpt)
    path = str(tmp_path / "edited.pt")
    torch.save(ckpt, path)
    return path


@pytest.mark.parametrize("edit, says", [
    (lambda c: c.pop("config"), "its config is missing"),
    (lambda c: c["config"].update(hidden="16"), "config field hidden is '16', not an int"),
    (lambda c: c["config"].update(env_residual=1), "config field env_residual is 1, not a bool"),
    (lambda c: c["config"].update(colour="red"), "unknown field 'colour'"),
    (lambda c: c["config"].update(lr=float("nan")), "config is invalid: --lr nan"),
    (lambda c: c["config"].update(hidden=32), "does not fit this config: size mismatch"),
    (lambda c: c.update(vocab="walk the hall"), "its vocab is missing"),
    (lambda c: c.update(phase="dance"), "no phase"),
    (lambda c: c["model"]["policy.head.fc2.weight"].fill_(float("nan")), "hold NaN or infinite values"),
    (lambda c: c["model"].update(extra=torch.ones(1)), "does not fit this config: Unexpected key"),
])
def test_a_checkpoint_that_is_not_what_it_claims_is_refused(edit, says, runs, tmp_path, capsys):
    path = edited_checkpoint(runs, tmp_path, edit)
    assert says in main_error(rpa.main, ["eval", path, "--data-dir", runs["data"]], capsys)
    assert says in main_error(rpa.main, ["export", path, tmp_path / "x.npz"], capsys)  # export checks the same
    assert not (tmp_path / "x.npz").exists()


def test_an_empty_or_huge_checkpoint_is_refused(runs, tmp_path, capsys):
    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    assert "it is empty, truncated" in main_error(rpa.main, ["eval", empty, "--data-dir", runs["data"]], capsys)
    huge = tmp_path / "huge.pt"
    with open(huge, "wb") as f:
        f.truncate(E.MAX_MODEL_BYTES + 1)  # sparse: no disk used, nothing read
    assert "far larger" in main_error(rpa.main, ["export", huge, tmp_path / "x.npz"], capsys)
    assert not (tmp_path / "x.npz").exists()


def test_a_pickled_checkpoint_gets_one_clean_line_and_no_blank_line(tmp_path, monkeypatch):
    monkeypatch.setenv("EVIL_MARK", str(tmp_path / "executed"))
    path = str(tmp_path / "evil.pt")
    torch.save({"phase": "xe", "model": {}, "payload": Evil()}, path)
    p = cli("eval", path)
    assert p.returncode == 2 and not (tmp_path / "executed").exists()
    assert p.stderr == "error: checkpoint %s cannot be loaded safely: it is damaged or holds pickled Python objects " \
                       "(refused, none of it run)\n" % path


@pytest.mark.parametrize("cmd, says", [
    (["eval", "CKPT", "--batch", "0"], "--batch: 0 is out of range"),
    (["eval", "CKPT", "--limit", "-1"], "--limit: -1 is out of range"),
    (["eval", "CKPT", "--split", "val_seen,val_seen"], "--split val_seen,val_seen names a split twice"),
    (["train", "--phase", "xe", "--out", "OUT", "--seed", "-1"], "--seed -1 is out of range"),
    (["train", "--phase", "xe", "--out", "OUT", "--seed", str(2 ** 40)], "--seed %d is out of range" % 2 ** 40),
    (["train", "--phase", "xe", "--out", "OUT", "--env-dropout", "1"], "--env-dropout 1.0 is out of range"),
    (["train", "--phase", "xe", "--out", "OUT", "--gamma", "inf"], "--gamma inf: not a finite number"),
])
def test_numeric_options_out_of_range_rpa(cmd, says, runs, tmp_path, capsys):
    cmd = [os.path.join(runs["xe"], "last.pt") if a == "CKPT" else tmp_path / "run" if a == "OUT" else a for a in cmd]
    assert says in main_error(rpa.main, [*cmd, "--data-dir", runs["data"]], capsys)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("cmd, says", [
    (["eval", "--seed", "-1"], "--seed: -1 is out of range"),
    (["eval", "--seed", str(2 ** 40)], "is out of range"),
    (["eval", "--max-steps", "0"], "--max-steps: 0 is out of range"),
    (["teacher", "--cap", "-5"], "--cap: -5 is out of range"),
])
def test_numeric_options_out_of_range_env_r2r(cmd, says, runs, capsys):
    assert says in main_error(r2r_tools.main, ["--data-dir", runs["data"], *cmd], capsys)


@pytest.mark.parametrize("cmd, says", [
    (["train", "--iters", "0"], "--iters: 0 is out of range"),
    (["sim", "--seconds", "-1"], "--seconds: -1 is out of range"),
    (["sim", "--seconds", "nan"], "--seconds: nan is out of range"),
])
def test_numeric_options_out_of_range_bench(cmd, says, runs, capsys):
    assert says in main_error(bench.main, ["--data-dir", runs["data"], *cmd], capsys)


def test_numeric_options_out_of_range_infer_numpy(runs, capsys):
    assert "--limit: -1 is out of range" in main_error(N.main, [runs["npz"], "--limit", "-1"], capsys)
    assert "--batch: 0 is out of range" in main_error(N.main, [runs["npz"], "--batch", "0"], capsys)


UNWRITABLE = {"a directory": lambda t: t, "under a file": lambda t: t / "file.txt" / "x.json",
              "a read-only place": lambda t: "/proc/rpa-test/x.json"}


@pytest.mark.parametrize("where", list(UNWRITABLE))
def test_an_output_that_cannot_be_written_is_refused_before_any_work(where, runs, tmp_path, capsys):
    (tmp_path / "file.txt").write_text("a file")
    bad = UNWRITABLE[where](tmp_path)
    folder = tmp_path / "file.txt" if where == "a directory" else os.path.dirname(str(bad))  # for folder outputs
    ckpt = os.path.join(runs["xe"], "last.pt")
    data = ["--data-dir", runs["data"]]
    for main, argv in ((rpa.main, ["export", ckpt, bad]), (rpa.main, ["eval", ckpt, "--out", bad, *data]),
                       (rpa.main, ["eval", ckpt, "--out-dir", folder, *data]),
                       (rpa.main, ["train", "--phase", "xe", "--out", folder, *runs["flags"]]),
                       (N.main, [runs["npz"], "--out", bad, *data]), (r2r_tools.main, [*data, "eval", "--out", bad]),
                       (r2r_tools.main, ["download", "--dest", folder, "--r2r-base", "http://127.0.0.1:9"])):
        assert "cannot write" in main_error(main, argv, capsys), argv
    assert (tmp_path / "file.txt").read_text() == "a file"


def test_writes_that_fail_are_one_line_too(tmp_path, capsys):
    """The writers' own answer, for what the check before the work cannot foresee (such as a full disk)."""
    with pytest.raises(E.DataError, match="cannot write /proc/rpa-test/x.json"):
        E.write_json("/proc/rpa-test/x.json", [])

    def full(f):
        raise OSError(28, "No space left on device")

    with pytest.raises(E.DataError, match="No space left on device"):
        E.atomic_save(str(tmp_path / "x.json"), full)
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("edit, says", [
    (lambda t: t[0].update(heading="north"), "item 0 is not an R2R task"),
    (lambda t: t[1].update(instructions="walk"), "item 1 is not an R2R task"),
    (lambda t: t[0].update(path="a0 a5"), "item 0 is not an R2R task"),
    (lambda t: t[0].update(heading=float("nan")), "item 0 is not an R2R task"),
])
def test_task_files_with_fields_of_the_wrong_type_are_refused(edit, says, synth_dir, capsys):
    path = os.path.join(synth_dir, "R2R_val_seen.json")
    with open(path) as f:
        tasks = json.load(f)
    edit(tasks)
    with open(path, "w") as f:
        json.dump(tasks, f)
    assert says in main_error(r2r_tools.main, ["--data-dir", synth_dir, "eval", "--split", "val_seen"], capsys)


@pytest.mark.parametrize("edit", [
    lambda g: g[0]["pose"].__setitem__(3, "1.5"),
    lambda g: g[0].update(pose=[0.0] * 15),
    lambda g: g[1].update(visible=[1] * len(g)),
    lambda g: g[2].update(included="yes"),
])
def test_graph_files_with_fields_of_the_wrong_type_are_refused(edit, synth_dir):
    path = os.path.join(synth_dir, "connectivity", "synthA_connectivity.json")
    with open(path) as f:
        graph = json.load(f)
    edit(graph)
    with open(path, "w") as f:
        json.dump(graph, f)
    with pytest.raises(E.DataError, match="is not a connectivity graph"):
        E.load(synth_dir, "val_seen")


def test_absurd_files_are_refused_unread(runs, tmp_path, capsys):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100000 + "]" * 100000)
    assert "nested too deeply" in main_error(r2r_tools.main, ["--data-dir", runs["data"], "score", deep, "--split", "val_seen"],
                                             capsys)
    big = tmp_path / "big.json"
    with open(big, "wb") as f:
        f.truncate(E.MAX_JSON_BYTES + 1)
    assert "far larger" in main_error(r2r_tools.main, ["--data-dir", runs["data"], "score", big, "--split", "val_seen"], capsys)
    # An .npz whose array header claims terabytes that the file does not hold: refused before NumPy allocates it.
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False, "shape": (10 ** 12,)})
    claim, name = tmp_path / "claims.npz", "encoder.embedding.weight.npy"
    with zipfile.ZipFile(claim, "w") as z, zipfile.ZipFile(runs["npz"]) as export:
        for n in export.namelist():
            z.writestr(n, header.getvalue() + b"\0" * 64 if n == name else export.read(n))
    assert "more than the file holds" in main_error(N.main, [claim, "--data-dir", runs["data"]], capsys)


def test_resnet_features_that_are_not_finite_are_refused(synth_dir, tmp_path):
    w, _, _ = E.load(synth_dir, "val_seen", features="none")
    x = np.ones((E.N_VIEWS, 4), np.float32)
    lines = []
    for g, vp in enumerate(w.vp_ids):
        f = x.copy()
        f[0, 0] = np.nan if g == 3 else 1
        lines.append("\t".join([w.scans[w.scan_of[g]], vp, "640", "480", "60",
                                base64.b64encode(f.tobytes()).decode()]))
    (tmp_path / "r.tsv").write_text("\n".join(lines) + "\n")
    with pytest.raises(E.DataError, match="r.tsv:4: features that are not finite"):
        E.load(synth_dir, "val_seen", features="resnet:%s" % (tmp_path / "r.tsv"))


def test_output_piped_into_a_reader_that_has_gone_ends_quietly(runs):
    for script, args in (("rpa.py", ["eval", os.path.join(runs["xe"], "last.pt"), "--data-dir", runs["data"]]),
                         ("support.r2r_tools", ["--data-dir", runs["data"], "eval", "--split", "val_seen"])):
        p = subprocess.Popen(conftest.command(script, *args), cwd=ROOT, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
        p.stdout.close()  # as `| head -0` does
        err = p.stderr.read()
        assert p.wait(60) == 141 and err == "", (script, err)


# ----------------------------------------------------------------------------------------------------------
# The feature cache and the permissions of written files


def test_an_edited_graph_never_reuses_stale_features(synth_dir, tmp_path):
    cache = str(tmp_path / "cache")
    before = E.World(synth_dir, [conftest.SCAN_A], cache_dir=cache).feats
    path = os.path.join(synth_dir, "connectivity", "synthA_connectivity.json")
    with open(path) as f:
        graph = json.load(f)
    graph[2]["pose"][3] += 0.7  # a2 moves, the number of viewpoints stays
    with open(path, "w") as f:
        json.dump(graph, f)
    world = E.World(synth_dir, [conftest.SCAN_A], cache_dir=cache)
    np.testing.assert_array_equal(world.feats, E.geometry_features(*world.graph[conftest.SCAN_A]))
    assert not np.array_equal(world.feats, before)
    assert len(os.listdir(os.path.join(cache, "geometry-v%d" % E.GEOMETRY_VERSION))) == 2


def test_written_files_follow_the_umask(runs, tmp_path):
    old = os.umask(0o027)
    try:
        E.write_json(str(tmp_path / "r.json"), [])
        R.save_checkpoint(str(tmp_path / "c.pt"), phase="xe", model={})
        assert rpa.main(["export", os.path.join(runs["xe"], "last.pt"), str(tmp_path / "m.npz")]) == 0
    finally:
        os.umask(old)
    for name in ("r.json", "c.pt", "m.npz"):
        assert os.stat(tmp_path / name).st_mode & 0o777 == 0o640, name


def test_a_feature_cache_of_nan_is_recomputed_not_trusted(synth_dir, tmp_path):
    """A cache file of the right shape and dtype but NaN values (docs/reliability.md: a damaged cache is
    recomputed). Planted bug caught: the finite check left out of load_features (the NaN features are used)."""
    cache = str(tmp_path / "cache")
    good = E.World(synth_dir, [conftest.SCAN_A], cache_dir=cache).feats.copy()
    folder = os.path.join(cache, "geometry-v%d" % E.GEOMETRY_VERSION)
    (name,) = os.listdir(folder)
    np.save(os.path.join(folder, name), np.full_like(good, np.nan))
    world = E.World(synth_dir, [conftest.SCAN_A], cache_dir=cache)
    np.testing.assert_array_equal(world.feats, good)
    assert np.isfinite(np.load(os.path.join(folder, name))).all()  # and the cache is repaired


@pytest.mark.parametrize("args, script, says", [
    (["score", "R.json", "--split", "val_unseen,val_unseen"], "support.r2r_tools", "split val_unseen is named twice"),
    (["infer", "--batch", "0"], "support.bench", "--batch: 0 is out of range (1 to 10000)"),
    (["infer", "--batch", "nan"], "support.bench", "--batch: 'nan' is not an integer"),
    (["infer", "--seed", "-1"], "support.bench", "--seed: -1 is out of range"),
    (["train", "--phase", "xe", "--out", "OUT", "--features", "resnet:BINARY"], "rpa.py",
     "BINARY:1: expected 6 tab-separated fields"),
])
def test_more_bad_input_gets_one_line_and_exit_2(args, script, says, synth_dir, tmp_path, capsys):
    """Each of these ended in a traceback (StopIteration, UnicodeDecodeError) or ran on. Planted bugs caught:
    load_tasks without the repeated-split check; bench_infer's --batch and --seed as plain ints; the ResNet
    reader opening the file as UTF-8 text."""
    (tmp_path / "BINARY").write_bytes(bytes(range(256)) * 40)
    (tmp_path / "R.json").write_text("[]")
    args = [str(tmp_path / a) if a in ("OUT", "R.json") else a.replace("BINARY", str(tmp_path / "BINARY"))
            for a in args]
    data = ["--data-dir", synth_dir] if script != "support.bench" else []
    main = {"support.r2r_tools": r2r_tools.main, "support.bench": bench.main, "rpa.py": rpa.main}[script]
    line = main_error(main, data + args if script == "support.r2r_tools" else args + data, capsys)
    assert says.replace("BINARY", str(tmp_path / "BINARY")) in line, line
    assert not (tmp_path / "OUT").exists()



# ----------------------------------------------------------------------------------------------------------
# No output of any CLI may be, or lie inside, anything the command reads (its checkpoint or export, the data
# folder, the feature cache, a ResNet file), compared as resolved real paths; and `rpa.py train --out` starts
# afresh only in a folder that holds no work of a run (no best.pt, no rows in log.jsonl) and nothing else but
# train.sh's and temporary files. Every case runs the CLI's main() in this process (a refusal is the code's, not the
# process's) and compares the hashes of every file before and after: a refusal is one line "error: ...", exit 2,
# and no file changed.

SMOKE = ["--preset", "smoke", "--batch-size", "4", "--iters", "4", "--ckpt-every", "2", "--val-every", "2", "--quiet"]


MAINS = {"rpa.py": rpa.main, "infer_numpy.py": N.main, "support.r2r_tools": r2r_tools.main}


def run_cli(capsys, script, *args):
    """The command's main() in this process: its one line "error: ..." of exit 2 (main_error), else the test fails."""
    return main_error(MAINS[script], args, capsys)


def hashes(*folders):
    """{path: sha256} of every file under the folders (but a run folder's .lock, which names the process that
    last owned it), symlinks not followed; a symlink counts by its target's name."""
    out = {}
    for folder in folders:
        for root, _, names in os.walk(folder):
            for n in names:
                path = os.path.join(root, n)
                if n == ".lock":
                    continue
                if os.path.islink(path):
                    out[path] = "link:" + os.readlink(path)
                else:
                    with open(path, "rb") as f:
                        out[path] = hashlib.sha256(f.read()).hexdigest()
    return out


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """A synthetic data folder, a finished smoke xe run (trained by rpa.main) and its export; the geometry
    feature cache ($R2R_CACHE, set by conftest for the session) now holds the features of both scans."""
    root = tmp_path_factory.mktemp("outputs")
    data = conftest.write_synthetic(root / "r2r")
    xe = str(root / "xe")
    assert rpa.main(["train", "--phase", "xe", "--out", xe, "--data-dir", data, *SMOKE]) == 0
    assert rpa.main(["export", os.path.join(xe, "last.pt"), str(root / "xe.npz")]) == 0
    cache = os.environ["R2R_CACHE"]
    cached = sorted(os.path.join(r, n) for r, _, ns in os.walk(cache) for n in ns if n.endswith(".npy"))
    assert cached, "no feature cache was written under %s" % cache
    return {"data": data, "xe": xe, "ckpt": os.path.join(xe, "last.pt"), "npz": str(root / "xe.npz"),
            "cache": cache, "cached": cached[0]}


def assert_refused_untouched(line, says, *folders, before):
    assert says in line, line
    assert hashes(*folders) == before


# ----------------------------------------------------------------------------------------------------------
# Outputs into the data folder, the feature cache, onto a ResNet file, through a symlink


DATA_CASES = {  # name: (script, args given the data folder D, the checkpoint C and the export M)
    "rpa eval --out D/R2R_val_unseen.json": (
        "rpa.py", lambda D, C, M: ["eval", C, "--data-dir", D, "--split", "val_unseen", "--out",
                                   os.path.join(D, "R2R_val_unseen.json")]),
    "infer_numpy --out D/connectivity/<scan>_connectivity.json": (
        "infer_numpy.py", lambda D, C, M: [M, "--data-dir", D, "--split", "val_unseen", "--out",
                                           os.path.join(D, "connectivity", "synthA_connectivity.json")]),
    "env_r2r eval --agent stop --out D/connectivity/scans.txt": (
        "support.r2r_tools", lambda D, C, M: ["--data-dir", D, "eval", "--agent", "stop", "--out",
                                       os.path.join(D, "connectivity", "scans.txt")]),
    "rpa eval --out-dir D/connectivity (new files inside the data folder)": (
        "rpa.py", lambda D, C, M: ["eval", C, "--data-dir", D, "--out-dir", os.path.join(D, "connectivity")]),
    "rpa train --out D/runs/xe (a new run folder inside the data folder)": (
        "rpa.py", lambda D, C, M: ["train", "--phase", "xe", "--data-dir", D, *SMOKE, "--out",
                                   os.path.join(D, "runs", "xe")]),
}


@pytest.mark.parametrize("case", list(DATA_CASES))
def test_an_output_in_the_data_folder_is_refused(case, made, capsys):
    """Planted bugs caught: check_output without its "lies in" rule (every case; the overwrites went through
    with exit 0); rpa.py eval's outputs checked against the checkpoints only (the rpa cases); env_r2r.py eval
    checked against the task files only (scans.txt); infer_numpy.py against its export only (the graph)."""
    script, args = DATA_CASES[case]
    before = hashes(made["data"])
    line = run_cli(capsys, script, *args(made["data"], made["ckpt"], made["npz"]))
    assert_refused_untouched(line, "which this command reads", made["data"], before=before)
    assert not os.path.exists(os.path.join(made["data"], "runs"))


def test_an_output_in_the_feature_cache_is_refused(made, tmp_path, capsys):
    """The default cache ($R2R_CACHE) and an explicit --cache-dir. Planted bug caught: env_r2r.inputs_of without
    the cache folder (each command overwrote the cached features, exit 0)."""
    before = hashes(made["cache"], made["data"])
    D, cached = made["data"], made["cached"]
    for script, args in (("rpa.py", ["eval", made["ckpt"], "--data-dir", D, "--out", cached]),
                         ("infer_numpy.py", [made["npz"], "--data-dir", D, "--out", cached]),
                         ("support.r2r_tools", ["--data-dir", D, "--cache-dir", made["cache"], "eval", "--agent", "stop",
                                         "--out", cached]),
                         ("rpa.py", ["train", "--phase", "xe", "--data-dir", D, *SMOKE, "--out",
                                     os.path.join(made["cache"], "run")])):
        assert_refused_untouched(run_cli(capsys, script, *args), "which this command reads", made["cache"],
                                 made["data"], before=before)
    assert not os.path.exists(os.path.join(made["cache"], "run"))


def test_an_output_onto_the_resnet_file_is_refused(made, tmp_path, capsys):
    """`--features resnet:PATH --out PATH`. Planted bug caught: env_r2r.inputs_of without the ResNet file."""
    tsv = tmp_path / "resnet.tsv"
    tsv.write_text("synthA\ta0\t640\t480\t60\tAAAA\n")
    before = hashes(str(tmp_path))
    line = run_cli(capsys, "rpa.py", "eval", made["ckpt"], "--data-dir", made["data"], "--features", "resnet:%s" % tsv,
                   "--out", tsv)
    assert_refused_untouched(line, "is an input", str(tmp_path), before=before)


def test_a_symlink_or_dotdot_into_the_data_folder_is_refused(made, tmp_path, capsys):
    """An output through a linked folder, a linked file, or `..`; a data folder given through a link. Planted
    bug caught: check_output comparing os.path.abspath, not os.path.realpath (the linked cases went through
    and replaced the task file, exit 0)."""
    D = made["data"]
    os.symlink(D, str(tmp_path / "data_link"))
    os.symlink(os.path.join(D, "R2R_val_seen.json"), str(tmp_path / "results.json"))
    os.makedirs(str(tmp_path / "a"))
    before = hashes(D, str(tmp_path))
    link = str(tmp_path / "data_link")
    for script, args in (
            ("rpa.py", ["eval", made["ckpt"], "--data-dir", D, "--split", "val_seen", "--out",
                        os.path.join(link, "R2R_val_seen.json")]),
            ("support.r2r_tools", ["--data-dir", D, "eval", "--agent", "stop", "--split", "val_seen", "--out",
                            tmp_path / "results.json"]),
            ("infer_numpy.py", [made["npz"], "--data-dir", link, "--out",
                                os.path.join(D, "connectivity", "synthB_connectivity.json")]),
            ("support.r2r_tools", ["--data-dir", D, "eval", "--agent", "stop", "--out",
                            os.path.join(str(tmp_path / "a"), "..", "data_link", "connectivity", "scans.txt")])):
        assert_refused_untouched(run_cli(capsys, script, *args), "this command", D, str(tmp_path), before=before)


# ----------------------------------------------------------------------------------------------------------
# rpa.py train --out: a new, empty or run folder, and no other run's work replaced


def train(capsys, made, out, *extra):
    return run_cli(capsys, "rpa.py", "train", "--phase", "xe", "--data-dir", made["data"], *SMOKE, "--out", out, *extra)


def rows(n, first=1):
    return "".join(json.dumps({"iteration": k, "xe": 1.0}) + "\n" for k in range(first, first + n))


HELD = "of another run and no last.pt to resume"


TRAIN_CASES = {  # name: (what the folder holds, extra flags, the refusal's words)
    "best.pt and log.jsonl of a finished run, its last.pt gone": (
        lambda made, out: [shutil.copy(os.path.join(made["xe"], n), out) for n in ("best.pt", "log.jsonl")],
        [], "holds log.jsonl and best.pt " + HELD),
    "best.pt alone": (lambda made, out: shutil.copy(os.path.join(made["xe"], "best.pt"), out), [],
                      "holds best.pt " + HELD),
    "a user's own file": (lambda made, out: open(os.path.join(out, "notes.txt"), "w").write("mine\n"), [],
                          "holds notes.txt, which no run of rpa.py writes"),
    "a user's own log.jsonl": (lambda made, out: open(os.path.join(out, "log.jsonl"), "w").write(
        '{"epoch": 1, "loss": 0.5}\n{"epoch": 2, "loss": 0.4}\n'), [], "holds log.jsonl " + HELD),
    "a killed run's rows, no last.pt": (
        lambda made, out: open(os.path.join(out, "log.jsonl"), "w").write(rows(3)), [], "holds log.jsonl " + HELD),
}


@pytest.mark.parametrize("case", list(TRAIN_CASES))
def test_train_into_a_folder_that_is_not_its_own_is_refused(case, made, tmp_path, capsys):
    """Planted bugs caught: the check of foreign files removed (a user's own file); Run.check_restart
    removed (every log.jsonl / best.pt case: replaced, exit 0)."""
    plant, extra, says = TRAIN_CASES[case]
    out = str(tmp_path / "run")
    os.makedirs(out)
    plant(made, out)
    before = hashes(out)
    assert_refused_untouched(train(capsys, made, out, *extra), says, out, before=before)
    assert not os.path.exists(os.path.join(out, "last.pt"))


def test_a_run_killed_before_its_first_checkpoint_is_refused_then_starts_afresh_once_cleared(made, tmp_path, capsys):
    """A run killed before its first checkpoint leaves .lock, log.jsonl with rows, a best.pt of an early
    validation, perhaps a temp file. The same command again, without --resume (there is no last.pt), is
    refused and leaves them untouched; once log.jsonl and best.pt are removed (what train.sh does with its own
    stage folder) it trains afresh, beside train.sh's done.json.tmp, and ends as an uninterrupted run.
    Planted bugs caught: check_restart removed (the rerun replaced the killed run's files); train.sh's files
    not allowed in --out (done.json.tmp: refused)."""
    flags = ["--iters", "40", "--ckpt-every", "40", "--val-every", "3"]
    out = str(tmp_path / "run")
    cmd = [sys.executable, os.path.join(ROOT, "rpa.py"), "train", "--phase", "xe", "--data-dir", made["data"],
           *SMOKE, *flags, "--out", out]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    log, end = os.path.join(out, "log.jsonl"), time.time() + 1800  # a safety net, not a speed asked for
    try:
        while time.time() < end and proc.poll() is None:
            if os.path.isfile(os.path.join(out, "best.pt")) and os.path.isfile(log) and open(log).read().count("\n") >= 4:
                break
            time.sleep(0.02)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert not os.path.exists(os.path.join(out, "last.pt")), "killed after its first checkpoint: rerun the test"
    assert 4 <= open(log).read().count("\n") < 40
    open(os.path.join(out, "done.json.tmp"), "w").close()  # train.sh's stage output, open while it trains
    open(os.path.join(out, ".tmp-killedwrite"), "w").close()  # a write the kill cut short
    before = hashes(out)
    assert "holds log.jsonl and best.pt " + HELD in main_error(rpa.main, cmd[2:], capsys)  # in this process
    assert hashes(out) == before
    os.remove(log)
    os.remove(os.path.join(out, "best.pt"))
    whole = str(tmp_path / "whole")
    beside = subprocess.Popen(cmd[:-1] + [whole], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                              text=True)  # the same run never killed, beside the rerun
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1800)
    assert p.returncode == 0, p.stderr[-2000:]
    assert [json.loads(x)["iteration"] for x in open(log)] == list(range(1, 41))
    assert beside.wait(1800) == 0, beside.stderr.read()[-2000:]
    assert open(log).read() == open(os.path.join(whole, "log.jsonl")).read()  # the same run as one never killed


# ----------------------------------------------------------------------------------------------------------
# No silent skips: conftest.py's real-data fixture and the tests marked as needing $R2R_DATA


PROBE = '''
import os
import pytest

def test_uses_the_fixture(real_dir):
    assert os.path.isdir(real_dir)

@pytest.mark.skipif(not os.path.isfile(os.path.join(os.environ.get("R2R_DATA", ""), "connectivity", "scans.txt")),
                    reason="needs the R2R data ($R2R_DATA)")
def test_marked():
    pass

def test_plain():
    pass
'''


@pytest.mark.parametrize("env, why, fail", [
    ({}, "R2R_DATA is not set", False),  # a developer without the data: skips, as before
    ({"CI": "false"}, "R2R_DATA is not set", False),
    ({"CI": "true"}, "CI is set and R2R_DATA is not", True),
    ({"R2R_DATA": "/nonexistent/r2r"}, "R2R_DATA=/nonexistent/r2r is not an R2R data folder", True),
    ({"R2R_DATA": "SYNTH", "CI": "1"}, None, False),  # a folder with connectivity/scans.txt
])
def test_when_the_real_data_tests_skip_fail_or_run(env, why, fail, synth, monkeypatch):
    """Planted bug caught: conftest.py's real_dir skipping (as it did) when CI is set or R2R_DATA is wrong."""
    monkeypatch.delenv("R2R_DATA", raising=False)
    monkeypatch.delenv("CI", raising=False)
    for k, v in env.items():
        monkeypatch.setenv(k, synth[0] if v == "SYNTH" else v)
    got_why, got_fail = conftest.real_data_problem()
    assert (got_why is None) == (why is None) and got_fail == fail
    assert why is None or why in got_why


def test_real_data_tests_fail_with_one_line_in_ci(tmp_path):
    """A test using real_dir and one marked skipif(... reason="needs the R2R data ($R2R_DATA)"), in a pytest
    run of their own with CI set and R2R_DATA wrong: both fail, each with one line saying why."""
    (tmp_path / "test_probe.py").write_text(PROBE)
    e = {k: v for k, v in os.environ.items() if k not in ("R2R_DATA", "CI")}
    e.update(CI="true", R2R_DATA="/nonexistent/r2r", PYTHONPATH=os.path.join(ROOT, "tests"), COLUMNS="400")
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "conftest", "-p", "no:cacheprovider", "-rfEs",
                        str(tmp_path / "test_probe.py")], cwd=str(tmp_path), env=e, capture_output=True, text=True,
                       timeout=600)
    out, says = p.stdout + p.stderr, "R2R_DATA=/nonexistent/r2r is not an R2R data folder (no connectivity/scans.txt)"
    assert p.returncode == 1, out
    assert "1 passed, 2 errors" in out and "skipped" not in out, out
    for test in ("test_uses_the_fixture", "test_marked"):  # the summary line, and a report of one line
        assert "ERROR test_probe.py::%s - Failed: %s" % (test, says) in out, out
        body = out.split("ERROR at setup of %s _" % test)[1].splitlines()[1:]
        body = body[: next(i for i, x in enumerate(body) if x.startswith(("_", "=")))]
        assert len(body) == 1 and says in body[0], out
    assert "Traceback" not in out and "def test_" not in out, out


def test_real_few_reads_its_data_when_r2r_data_is_relative(synth_dir, tmp_path, monkeypatch):
    """conftest.cut_to_scans (real_few's folder) given a relative data folder, as .ci/run gives
    R2R_DATA=../shared/r2r: the cut folder's links must reach the graphs, and the cut data load, from any working
    folder. Planted bug caught: the links made to the path as given (they dangled from the temporary folder, and
    every test on real_few was an E in the clean-clone CI of wip/test-speed)."""
    few = tmp_path / "few"
    few.mkdir()
    monkeypatch.chdir(os.path.dirname(synth_dir))
    few = conftest.cut_to_scans(os.path.basename(synth_dir), str(few), (conftest.SCAN_B,))
    monkeypatch.chdir(few)
    assert E.resolve_data_dir(few) == few
    assert {t["scan"] for t in E.load_tasks(few, "train,val_seen,val_unseen")} == {conftest.SCAN_B}
    world, episodes, _ = E.load(few, "val_seen", features="none")
    assert len(episodes) == 3  # task 13's three instructions

"""train.sh as a user runs it, in real processes, in seconds: every bad setting is refused before any work (one
line, exit 2); a failing stage stops it with that stage's exit status and leaves no .tmp file; a rerun skips what
is done and resumes what was killed; RPA's two controls train from RPA's start for as many iterations; RUNS is one
invocation's (a second is refused, changing nothing); Ctrl-C leaves no .tmp and says one line.

Most tests run train.sh with PYTHON=<a fake python> (FAKE below), which logs every call and fakes each step in a
moment, so they check train.sh's own logic; one runs the real env_r2r.py on data that names a missing scan.
The end-to-end run on the real code is tests/test_pipeline.py (slow)."""
import fcntl
import hashlib
import importlib.util
import json
import os
import pathlib
import re
import signal
import stat
import subprocess
import sys
import time

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
XDIST = ["-n", "2", "--dist", "loadfile"] if importlib.util.find_spec("xdist") else []  # train.sh test's, where installed
SETTINGS = ("PRESET", "FEATURES", "SEED", "SEEDS", "DEVICE", "ABLATION", "CONT_ITERS", "EVAL_LIMIT", "RUNS",
            "R2R_DATA", "PYTHON", "FAKE_LOG", "FAKE_FAIL", "JOBS", "OMP_NUM_THREADS", "FAKE_OMP_LOG", "FAKE_WAIT")
TRAINED = ["xe_sample", "rl", "envmodel", "xe_teacher", "rpa", "rpa_zeros", "rpa_untrained", "rl_cont",
           "rpa_progress", "rpa_progress_zeros", "rl_cont_progress"]  # JOBS=1
EVALUATED = {"xe_teacher", "xe_sample", "rl", "rl_cont", "rpa", "rpa_zeros", "rpa_untrained", "rpa_progress",
             "rpa_progress_zeros", "rl_cont_progress"}

FAKE = '''#!{python} -S
"""PYTHON for train.sh: appends each call's arguments to $FAKE_LOG and fakes the step in a moment; the set-up's
import check passes, other `-c` code runs for real. The call whose arguments, joined by spaces, match the regular
expression $FAKE_FAIL prints a line and fails with exit status 7 (a training run leaves its last.pt first, as
a killed one does). With $FAKE_WAIT=A:B,C:D..., call A waits (up to a minute) until call B has started, and fails
with exit status 9 if it never does: a training run is named by its folder, `rpa.py eval` eval or shuffled. While it
waits it is listed in $FAKE_LOG.waiting; Ctrl-C there ends it half a second later as rpa.py ends (one line, exit
130), listed in $FAKE_LOG.interrupted."""
import json, os, re, sys
args = sys.argv[1:]
if args[0] == "-m":  # python -m support.report ...: logged as support.report ...
    args = args[1:]
if args[0] == "-c" and args[1].startswith("import numpy"):
    sys.exit(0)
if args[0] == "-c":
    os.execv({python!r}, [{python!r}] + args)
with open(os.environ["FAKE_LOG"], "a") as f:
    f.write(json.dumps(args) + "\\n")
if os.environ.get("FAKE_OMP_LOG"):
    with open(os.environ["FAKE_OMP_LOG"], "a") as f:
        f.write(os.environ.get("OMP_NUM_THREADS", "unset") + "\\n")
opt = lambda name: args[args.index(name) + 1]
touch = lambda path: open(path, "w").close()
me = (os.path.basename(opt("--out")) if args[:2] == ["rpa.py", "train"] else
      ("shuffled" if "--shuffle-instructions" in args else "eval") if args[:2] == ["rpa.py", "eval"] else None)
if me:
    touch(os.environ["FAKE_LOG"] + ".started." + me)
    other = dict(pair.split(":") for pair in os.environ.get("FAKE_WAIT", "").split(",") if pair).get(me)
    if other:
        import time
        try:
            with open(os.environ["FAKE_LOG"] + ".waiting", "a") as f:
                f.write(me + "\\n")
            for _ in range(600):
                if os.path.exists(os.environ["FAKE_LOG"] + ".started." + other):
                    break
                time.sleep(0.1)
            else:
                sys.stderr.write("error: %s never started beside %s\\n" % (other, me))
                sys.exit(9)
        except KeyboardInterrupt:
            time.sleep(0.5)  # a moment to end in, as a training finishing a write
            with open(os.environ["FAKE_LOG"] + ".interrupted", "a") as f:
                f.write(me + "\\n")
            sys.stderr.write("error: interrupted; every file written so far is complete (a training continues with "
                             "--resume)\\n")
            sys.exit(130)
if args[:2] == ["rpa.py", "train"]:
    out = opt("--out")
    if ("--resume" in args) != os.path.exists(os.path.join(out, "last.pt")):
        sys.exit("error: --resume given for a run with no last.pt, or missing for one with it")
    if "--resume" not in args and any(os.path.exists(os.path.join(out, n)) for n in ("log.jsonl", "best.pt")):
        sys.exit("error: %s holds a killed run's log.jsonl or best.pt and no last.pt" % out)  # as rpa.py refuses
    os.makedirs(out, exist_ok=True)
    touch(os.path.join(out, "last.pt"))
if os.environ.get("FAKE_FAIL") and re.search(os.environ["FAKE_FAIL"], " ".join(args)):
    print('{{"partial": 1}}')
    sys.stderr.write("error: a fake failure\\n")
    sys.exit(7)
if args[:2] == ["rpa.py", "train"]:
    touch(os.path.join(out, "best.pt"))
elif args[:2] == ["rpa.py", "eval"]:
    shuffled = ".shuffled" if "--shuffle-instructions" in args else ""
    for ckpt in (a for a in args if a.endswith(".pt")):
        name, which = os.path.basename(os.path.dirname(ckpt)), os.path.basename(ckpt)[:-3]
        for split in opt("--split").split(","):
            touch(os.path.join(opt("--out-dir"), "%s_%s_%s%s.metrics.json" % (name, which, split, shuffled)))
elif args[:2] == ["rpa.py", "export"]:
    touch(args[3])
elif args[0] == "support.report":
    out = opt("--out") if "--out" in args else args[1]
    os.makedirs(out, exist_ok=True)
    touch(os.path.join(out, "results.md"))
print('{{"iteration": 4, "sr": 0.5}}')
'''


@pytest.fixture
def fake(tmp_path):
    """(path of the fake python, path of its call log)."""
    path = tmp_path / "fake_python"
    path.write_text(FAKE.format(python=sys.executable))
    path.chmod(path.stat().st_mode | stat.S_IEXEC)
    return str(path), tmp_path / "calls.jsonl"


def environment(env, **settings):
    return {**{k: v for k, v in os.environ.items() if k not in SETTINGS}, **env, **settings}


def train_sh(env, *args, **settings):
    return subprocess.run(["bash", os.path.join(ROOT, "train.sh"), *args], cwd=ROOT, env=environment(env, **settings),
                          capture_output=True, text=True, timeout=300)


def started(env, **settings):
    """train.sh started in a process group of its own, as a terminal starts a command, with SIGINT at its default
    (a shell that started these tests in the background may have left it ignored, and bash cannot trap it then)."""
    return subprocess.Popen(["bash", os.path.join(ROOT, "train.sh")], cwd=ROOT, env=environment(env, **settings),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def until(condition, what, seconds=60):
    for _ in range(seconds * 20):
        if condition():
            return
        time.sleep(0.05)
    raise AssertionError("never happened: " + what)


def calls(log):
    return [json.loads(line) for line in open(log)] if log.exists() else []


def trainings(log):
    """{run name: its `rpa.py train` arguments after the fixed ones}, in the order of the calls."""
    out = {}
    for c in calls(log):
        if c[:2] == ["rpa.py", "train"]:
            out.setdefault(os.path.basename(c[c.index("--out") + 1]), []).append(c)
    return out


def leftovers(*folders):
    """Every .tmp file (and folder) under the folders."""
    return [str(p) for f in folders if os.path.exists(f) for p in pathlib.Path(f).rglob("*.tmp")]


def without(args, *drop):
    """args without the flags in drop and the value after each."""
    out, skip = [], False
    for a in args:
        if skip:
            skip = False
        elif a in drop:
            skip = True
        else:
            out.append(a)
    return out


# ----------------------------------------------------------------------------------------------------------
# Every bad setting: one line, exit 2, before the set-up, the data, the baselines or any training

BAD = [
    ({"PRESET": "huge"}, "PRESET=huge"),
    ({"FEATURES": "pixels"}, "FEATURES=pixels"),
    ({"FEATURES": "resnet:"}, "FEATURES=resnet:"),
    ({"FEATURES": "resnet:{tmp}/missing.tsv"}, "FEATURES=resnet:{tmp}/missing.tsv"),
    ({"FEATURES": "resnet:{tmp}/folder"}, "FEATURES=resnet:{tmp}/folder"),
    ({"SEED": "-1"}, "SEED=-1"),
    ({"SEEDS": "0 x"}, "seed x"),
    ({"SEEDS": "*"}, "seed *"),
    ({"SEEDS": "1000000000"}, "SEEDS=1000000000"),
    ({"SEEDS": " "}, "SEEDS is empty"),
    ({"SEEDS": ""}, "SEEDS is empty"),
    ({"SEED": " "}, "SEED is empty"),
    ({"SEED": ""}, "SEED is empty"),
    ({"SEED": "abc", "SEEDS": "1"}, "SEED=abc and SEEDS=1 differ"),
    ({"SEED": "1", "SEEDS": "0 1"}, "SEED=1 and SEEDS=0 1 differ"),
    ({"PRESET": ""}, "PRESET is empty"),
    ({"FEATURES": " "}, "FEATURES is empty"),
    ({"DEVICE": ""}, "DEVICE is empty"),
    ({"ABLATION": ""}, "ABLATION is empty"),
    ({"EVAL_LIMIT": ""}, "EVAL_LIMIT is empty"),
    ({"CONT_ITERS": ""}, "CONT_ITERS is empty"),
    ({"JOBS": ""}, "JOBS is empty"),
    ({"R2R_DATA": ""}, "R2R_DATA is empty"),
    ({"PYTHON": ""}, "PYTHON is empty"),
    ({"PYTHON": "/nonexistent/python"}, "PYTHON=/nonexistent/python: not a Python"),
    ({"PYTHON": "{tmp}/file"}, "PYTHON={tmp}/file: not a Python"),
    ({"PYTHON": "{tmp}/folder"}, "PYTHON={tmp}/folder: not a Python"),
    ({"SEEDS": "1 1"}, "seed 1 is named twice"),
    ({"SEEDS": "2 1 02"}, "seed 2 is named twice"),
    ({"DEVICE": "tpu"}, "DEVICE=tpu"),
    ({"ABLATION": "all"}, "ABLATION=all"),
    ({"ABLATION": "rewards x"}, "ABLATION=rewards x"),
    ({"CONT_ITERS": "abc"}, "CONT_ITERS=abc"),
    ({"CONT_ITERS": "-1"}, "CONT_ITERS=-1"),
    ({"CONT_ITERS": "1e3"}, "CONT_ITERS=1e3"),
    ({"CONT_ITERS": "10000001"}, "CONT_ITERS=10000001"),
    ({"EVAL_LIMIT": "abc"}, "EVAL_LIMIT=abc"),
    ({"EVAL_LIMIT": "-5"}, "EVAL_LIMIT=-5"),
    ({"EVAL_LIMIT": "99999999999999999999"}, "EVAL_LIMIT=99999999999999999999"),
    ({"PRESET": "smoke", "EVAL_LIMIT": " 5"}, "EVAL_LIMIT= 5"),
    ({"RUNS": ""}, "RUNS is empty"),
    ({"RUNS": "  "}, "RUNS is empty"),
    ({"RUNS": "{tmp}/file"}, "RUNS={tmp}/file"),
    ({"RUNS": "{tmp}/file/runs"}, "RUNS={tmp}/file/runs"),
    ({"RUNS": "-x"}, "RUNS=-x starts with -"),
    ({"RUNS": "/proc/runs"}, "RUNS=/proc/runs: /proc is not a folder this user can write"),
    ({"RUNS": "{data}"}, "RUNS={data} lies in the R2R data folder"),
    ({"RUNS": "{data}/connectivity/runs"}, "lies in the R2R data folder"),
    ({"R2R_DATA": "/nonexistent"}, "R2R_DATA=/nonexistent"),
    ({"R2R_DATA": "{tmp}/folder"}, "R2R_DATA={tmp}/folder"),
    ({"R2R_DATA": "{tmp}/file"}, "R2R_DATA={tmp}/file"),
]


def refused(p, says):
    lines = p.stderr.splitlines()
    assert p.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") and says in lines[0], \
        (p.returncode, p.stderr)


def snapshot(top):
    """{path: (its bytes' hash, its time)} of a file, or of every file under a folder (and each folder's name)."""
    top = pathlib.Path(top)
    paths = [top] if top.is_file() else sorted(top.rglob("*"))
    return {str(p): (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns) if p.is_file() else "folder"
            for p in paths}


def assert_no_work(tmp_path, before, log):
    """Nothing was written under tmp_path (the RUNS folder, the data, the fake's call log: no python was
    started, so no set-up, download, baseline or training)."""
    assert not log.exists(), "python was started: %s" % calls(log)
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize("setting, says", BAD, ids=["%s=%s" % kv for s, _ in BAD for kv in list(s.items())[-1:]])
def test_a_bad_setting_is_refused_before_any_work(setting, says, fake, synth_dir, tmp_path):
    """Planted bugs caught, one at a time: each check of train.sh's settings block removed (FEATURES' file,
    repeated seeds, CONT_ITERS, EVAL_LIMIT, an empty RUNS, RUNS in the data folder, RUNS' writable folder,
    R2R_DATA, the empty settings, SEED against SEEDS, a leading - of RUNS, PYTHON): that setting's cases reach the
    fake python, or a later error that is not one line of exit 2 (PRESET= ran the cpu pipeline, SEED= seed 0, SEED=abc
    SEEDS=1 seed 1, RUNS=-x ended in mkdir's exit 1, PYTHON=/nonexistent/python in two lines and exit 127); RUNS'
    folder checked by its permission bits (-w), not tried: /proc/runs passed as root and ended in a mkdir error;
    `set -f` removed: SEEDS="*" became the file names of the checkout."""
    (tmp_path / "file").write_text("not a folder")
    (tmp_path / "folder").mkdir()
    fill = lambda s: s.format(tmp=tmp_path, data=synth_dir)  # noqa: E731
    env = {"RUNS": str(tmp_path / "runs"), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]),
           "PRESET": "smoke"}
    before = snapshot(tmp_path)
    p = train_sh(env, **{k: fill(v) for k, v in setting.items()})
    refused(p, fill(says))
    assert_no_work(tmp_path, before, fake[1])


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads and writes every file whatever its mode")
@pytest.mark.parametrize("what", ["features", "runs"])
def test_an_unreadable_feature_file_or_unwritable_runs_folder_is_refused(what, fake, synth_dir, tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    (locked / "feat.tsv").write_text("x")
    env = {"RUNS": str(tmp_path / "runs"), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1])}
    if what == "features":
        (locked / "feat.tsv").chmod(0)
        env["FEATURES"] = "resnet:%s" % (locked / "feat.tsv")
    else:
        locked.chmod(0o500)
        env["RUNS"] = str(locked / "runs")
    before = snapshot(tmp_path)
    try:
        refused(train_sh(env), "FEATURES=" if what == "features" else "RUNS=")
    finally:
        locked.chmod(0o700)
        (locked / "feat.tsv").chmod(0o600)
    assert_no_work(tmp_path, before, fake[1])


def test_an_argument_other_than_test_is_refused(fake, synth_dir, tmp_path):
    """`bash train.sh smoke` (a setting written as an argument): one line, exit 2, no work. Planted bug caught: the
    argument check removed (the cpu pipeline started)."""
    env = {"RUNS": str(tmp_path / "runs"), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1])}
    before = snapshot(tmp_path)
    refused(train_sh(env, "smoke"), "smoke: train.sh takes no argument but test")
    assert_no_work(tmp_path, before, fake[1])


def test_device_cuda_is_checked_before_any_work(fake, synth_dir, tmp_path):
    """DEVICE=cuda where torch sees no CUDA device: one line, exit 2, after the set-up and before the data or any
    stage (it failed after the baselines); where torch sees one, the pipeline runs. Planted bug caught: the CUDA
    check removed (the baselines ran, then the fake's stages with --device cuda)."""
    cuda = subprocess.run([sys.executable, "-c", "import sys, torch; sys.exit(not torch.cuda.is_available())"]
                          ).returncode == 0
    env = {"RUNS": str(tmp_path / "runs"), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]),
           "PRESET": "smoke", "DEVICE": "cuda"}
    before = snapshot(tmp_path)
    p = train_sh(env)
    if cuda:
        assert p.returncode == 0 and calls(fake[1])[-1][0] == "support.report", p.stderr[-3000:]
    else:
        refused(p, "DEVICE=cuda: torch sees no CUDA device")
        assert_no_work(tmp_path, before, fake[1])


# ----------------------------------------------------------------------------------------------------------
# RUNS is one invocation's; Ctrl-C


def test_a_second_train_sh_on_the_same_runs_is_refused_and_changes_nothing(fake, synth_dir, tmp_path):
    """A second train.sh on the same RUNS while the first trains RPA (the issue's case): one line naming the
    first's process, exit 2, no python call, every file and folder under RUNS as it was (bytes and times); the
    first then goes on to its end: RPA done, evaluated, the report, no .tmp, machines.txt one line. Planted bugs
    caught: the lock removed (the second trained RPA again, rewrote wall_s and started, appended to machines.txt,
    and exited 0; the first's `mv` of done.json.tmp then failed); the lock file opened with `>` (emptied: the
    message named no process)."""
    runs = tmp_path / "runs"
    env = {"RUNS": str(runs), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]), "PRESET": "smoke",
           "JOBS": "1"}  # one stage at a time: nothing of the first's moves while RPA waits
    first = started(env, FAKE_WAIT="rpa:go")
    try:
        until(lambda: os.path.exists(str(fake[1]) + ".waiting") or first.poll() is not None, "the first in RPA")
        assert first.poll() is None, first.communicate()
        before = snapshot(runs)
        second_log = tmp_path / "second.jsonl"
        p = train_sh(env, FAKE_LOG=str(second_log))
        refused(p, "RUNS=%s is in use by another train.sh (process %d)" % (runs, first.pid))
        assert snapshot(runs) == before and not second_log.exists()
        open(str(fake[1]) + ".started.go", "w").close()
        out, err = first.communicate(timeout=120)
    finally:
        if first.poll() is None:
            first.kill()
    run = runs / "smoke-geometry-s0"
    assert first.returncode == 0, err[-3000:]
    assert (run / "rpa" / "done.json").exists() and (run / "eval" / "rpa_last_val_unseen.metrics.json").exists()
    assert calls(fake[1])[-1][0] == "support.report" and (run / "results.md").exists()
    assert leftovers(tmp_path) == [] and len((run / "machines.txt").read_text().splitlines()) == 1


def test_train_sh_test_takes_no_lock(fake, synth_dir, tmp_path):
    """`bash train.sh test` (CI) runs the suite whether or not RUNS is locked, and creates nothing there; the
    pipeline is refused while another holds the lock, changing nothing. Planted bug caught: the lock taken
    before the `test` branch (RUNS created with its lock file, and the tests refused while it was held). With
    xdist's two processes the suite runs at one thread each (two threads each on two cores spin: planted, the
    export dropped, caught)."""
    runs, omp = tmp_path / "runs", tmp_path / "omp.txt"
    env = {"RUNS": str(runs), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]), "FAKE_OMP_LOG": str(omp)}
    p = train_sh(env, "test", "-k", "nothing")
    assert p.returncode == 0 and calls(fake[1]) == [["pytest", "-q", "tests", *XDIST, "-k", "nothing"]], p.stderr
    assert omp.read_text() == ("1\n" if XDIST else "unset\n")
    assert not runs.exists()
    runs.mkdir()
    with open(runs / ".train.sh.lock", "w") as held:  # another train.sh's lock
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        held.write("12345\n")
        held.flush()
        before = snapshot(runs)
        assert train_sh(env, "test").returncode == 0 and len(calls(fake[1])) == 2
        refused(train_sh(env, PRESET="smoke"), "is in use by another train.sh (process 12345)")
        assert snapshot(runs) == before and len(calls(fake[1])) == 2


@pytest.mark.parametrize("jobs, seeds, hung", [("2", "0", ["xe_sample", "envmodel"]), ("1", "0", ["xe_sample"]),
                                               ("2", "0 1", ["xe_sample", "xe_sample"])],
                         ids=["two lanes", "one stage", "two seeds"])
def test_ctrl_c_leaves_no_tmp_and_says_one_line(jobs, seeds, hung, fake, synth_dir, tmp_path):
    """Ctrl-C (SIGINT to train.sh's process group, as a terminal sends it) while stages train, in two lanes, one at
    a time, and two seeds side by side: every training is interrupted (the fake's own line each) before train.sh
    ends; exit 130, train.sh's one line last and no "stopped" line; no stage starts after it; no .tmp (each stage's
    done.json.tmp removed); the rerun trains the stages afresh and ends. Planted bugs caught: the trap removed (no
    line; done.json.tmp left, and with the lanes train.sh ended before them); the trap's `wait` removed (train.sh
    said its line while the trainings still ended: theirs came after it); `lane` without its trap (each lane's
    "stopped: ... failed with exit status 130")."""
    env = {"RUNS": str(tmp_path / "runs"), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]),
           "PRESET": "smoke", "JOBS": jobs, "SEEDS": seeds}
    waiting = pathlib.Path(str(fake[1]) + ".waiting")
    p = started(env, FAKE_WAIT=",".join("%s:never" % name for name in set(hung)))
    try:
        until(lambda: waiting.exists() and sorted(waiting.read_text().split()) == sorted(hung) or p.poll() is not None,
              "every hung stage waiting")
        assert p.poll() is None, p.communicate()
        n = len(calls(fake[1]))
        os.killpg(p.pid, signal.SIGINT)
        out, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    lines = err.splitlines()
    assert p.returncode == 130, (p.returncode, err)
    assert lines[-1] == "error: interrupted; train.sh goes on from here when started again with the same settings"
    assert [x for x in lines if x.startswith("error: interrupted; train.sh")] == lines[-1:], err
    assert not any("stopped" in x for x in lines), err
    assert sorted(pathlib.Path(str(fake[1]) + ".interrupted").read_text().split()) == sorted(hung)
    assert len([x for x in lines if x.startswith("error: interrupted; every file")]) == len(hung), err
    assert len(calls(fake[1])) == n and leftovers(tmp_path) == [], leftovers(tmp_path)
    again = train_sh(env)
    assert again.returncode == 0, again.stderr[-3000:]
    assert leftovers(tmp_path) == []


def test_a_rerun_that_makes_nothing_new_keeps_the_reports(fake, synth_dir, tmp_path):
    """Two seeds, then the same command again: nothing trains or is evaluated, and neither seed's report nor the
    one over the seeds is redone (each results.md's bytes and time as they were; the first's wall time kept);
    ABLATION=predictor then trains rpa_plain and redoes all three; a seed's report cut short (no results.md) is
    redone, and only it. Planted bugs caught: `fresh` removed (the reports redone, each seed's with the rerun's
    --wall); `fresh` true whenever results.md exists (the reports without rpa_plain)."""
    runs = tmp_path / "runs"  # the cpu preset: the smoke preset's predictor is stand-alone already (no rpa_plain)
    env = {"RUNS": str(runs), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]), "PRESET": "cpu",
           "SEEDS": "0 1"}
    seed = [str(runs / ("cpu-geometry-s%d" % i)) for i in (0, 1)]
    def reports(n):  # (first run folder, over the seeds?) of each report made after call n
        return sorted((c[1], "--out" in c) for c in calls(fake[1])[n:] if c[0] == "support.report")
    assert train_sh(env).returncode == 0 and reports(0) == sorted([(seed[0], False), (seed[1], False), (seed[0], True)])
    kept = {f: snapshot(f) for f in (seed[0] + "/results.md", seed[1] + "/results.md",
                                     runs / "cpu-geometry" / "results.md")}
    n = len(calls(fake[1]))
    again = train_sh(env)
    assert again.returncode == 0, again.stderr[-3000:]
    assert calls(fake[1])[n:] == [] and reports(n) == []
    assert {f: snapshot(f) for f in kept} == kept and again.stderr.count("kept as it was") == 3
    n = len(calls(fake[1]))
    assert train_sh(env, ABLATION="predictor").returncode == 0
    assert reports(n) == sorted([(seed[0], False), (seed[1], False), (seed[0], True)])
    os.remove(seed[1] + "/results.md")
    n = len(calls(fake[1]))
    assert train_sh(env, ABLATION="predictor").returncode == 0 and reports(n) == [(seed[1], False)]


# ----------------------------------------------------------------------------------------------------------
# The stages, on the fake python


def test_the_stages_their_arguments_and_a_rerun_that_skips_them(fake, synth_dir, tmp_path):
    """The cpu preset's chain; rpa_zeros and rpa_untrained train from RPA's start with RPA's arguments and
    iterations (rpa_zeros: --imagination zeros, rpa_untrained: --imagination untrained and no --envmodel), and
    are evaluated; a rerun starts no stage again, nor the report. Planted bugs caught: rpa_untrained given
    --envmodel; a control without "${CONT[@]}"; a control left out of the evaluated names; a stage no longer skipped
    when done; a later invocation's evaluation log written over the first's (ABLATION=predictor on a finished seed);
    the report redone by a rerun that made nothing."""
    runs = tmp_path / "runs" / "new" / "nested"
    env = {"RUNS": str(runs), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]), "PRESET": "cpu",
           "SEED": "3"}
    p = train_sh(env)
    assert p.returncode == 0, p.stderr[-3000:]
    run = runs / "cpu-geometry-s3"
    t = trainings(fake[1])
    assert sorted(t) == sorted(TRAINED) and all(len(c) == 1 for c in t.values())
    args = {name: without(c[0][2:], "--out") for name, c in t.items()}
    for name in ("rpa", "rpa_zeros", "rpa_untrained", "rl_cont"):
        assert " ".join(args[name]).count("--iters 1000") == 1, args[name]
        assert "--init %s" % (run / "rl" / "last.pt") in " ".join(args[name])
    assert without(args["rpa_zeros"], "--imagination") == args["rpa"]
    assert "--imagination zeros" in " ".join(args["rpa_zeros"])
    assert without(args["rpa_untrained"], "--imagination") == without(args["rpa"], "--envmodel")
    assert "--imagination untrained" in " ".join(args["rpa_untrained"])
    assert "--imagination" not in args["rpa"] and "--envmodel" in args["rpa"]
    for name in EVALUATED:
        for which in ("best", "last"):
            for split in ("val_seen", "val_unseen"):
                assert (run / "eval" / ("%s_%s_%s.metrics.json" % (name, which, split))).exists(), (name, which, split)
        assert json.load(open(run / name / "done.json"))["final"] == {"iteration": 4, "sr": 0.5}
    evals = [c for c in calls(fake[1]) if c[:2] == ["rpa.py", "eval"]]
    assert {os.path.basename(os.path.dirname(a)) for c in evals for a in c if a.endswith(".pt")} == EVALUATED
    assert len(list(run.glob("baseline_*_val_*.json"))) == 6 and leftovers(tmp_path) == []

    n, report = len(calls(fake[1])), snapshot(run / "results.md")
    again = train_sh(env)
    assert again.returncode == 0, again.stderr[-3000:]
    later = [c[:2] for c in calls(fake[1])[n:]]
    assert later == [], later  # nothing runs again, not the export, not the report
    assert snapshot(run / "results.md") == report and "kept as it was" in again.stderr
    assert all("%s: done, skipped" % name in again.stderr for name in TRAINED)
    machines = (run / "machines.txt").read_text().splitlines()  # one line per invocation: its time and CPU
    assert len(machines) == 2 and all(re.match(r"^\d{4}-\d\d-\d\dT\S+Z .+, %d cores, OMP_NUM_THREADS=1, code \S+$" % (
        os.cpu_count()), m) for m in machines), machines  # every core, not nproc's OMP_NUM_THREADS
    log = run / "eval" / "log.txt"
    first = log.read_text()
    n = len(calls(fake[1]))
    assert train_sh({**env, "ABLATION": "predictor"}).returncode == 0  # a later invocation evaluates rpa_plain
    after = log.read_text()
    assert after.startswith(first) and len(after) > len(first)
    assert [c[:2] for c in calls(fake[1])[n:] if c[0] == "support.report"] == [["support.report", run.as_posix()]]


def test_settings_at_their_limits_are_accepted(fake, synth_dir, tmp_path):
    """Two seeds at the ends of their range (one written 007), SEED naming them too (the same words), the largest
    CONT_ITERS, EVAL_LIMIT=0, both ablations and a ResNet file: every stage runs, then the report over the seeds.
    Planted bug caught: SEED and SEEDS compared as strings (refused)."""
    (tmp_path / "my feat.tsv").write_text("x")
    env = {"RUNS": str(tmp_path / "runs"), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]),
           "PRESET": "cpu", "SEEDS": " 007\t999999999 ", "SEED": "007  999999999", "CONT_ITERS": "10000000",
           "EVAL_LIMIT": "0", "ABLATION": "rewards predictor", "FEATURES": "resnet:%s" % (tmp_path / "my feat.tsv")}
    p = train_sh(env)
    assert p.returncode == 0, p.stderr[-3000:]
    runs = ["cpu-resnet-my_feat-s7", "cpu-resnet-my_feat-s999999999"]  # cpu: its predictor_residual, so rpa_plain
    assert sorted(os.listdir(tmp_path / "runs")) == sorted(runs + ["cpu-resnet-my_feat", ".train.sh.lock"])
    c = calls(fake[1])
    assert c[-1] == (["support.report"] + [str(tmp_path / "runs" / r) for r in runs]
                     + ["--out", str(tmp_path / "runs" / "cpu-resnet-my_feat")])
    t = trainings(fake[1])
    assert {"rl_global", "rl_success", "rl_discounted", "rpa_plain"} <= set(t)
    for name in ("rpa", "rpa_zeros", "rpa_untrained", "rl_cont", "rpa_plain"):
        assert "--iters 10000000" in " ".join(t[name][0]), t[name]
    assert all(x[x.index("--limit") + 1] == "0" for x in c if "--limit" in x)
    assert any("--seed" in x and x[x.index("--seed") + 1] == "7" for x in c)


@pytest.mark.parametrize("jobs, omp", [("2", "1"), ("1", "unset")])
def test_several_seeds_train_side_by_side_at_one_thread_each(jobs, omp, fake, synth_dir, tmp_path):
    """JOBS=2 (the default) runs two seeds at once, each call with OMP_NUM_THREADS=1; JOBS=1 one after the
    other with the user's threads; then the report over both. A failing seed stops train.sh with its status and
    no report over the seeds. Planted bugs caught: OMP_NUM_THREADS not exported to the seeds; the seeds' exit
    statuses not collected (train.sh went on to the report after a failed seed)."""
    env = {"RUNS": str(tmp_path / "runs"), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]),
           "PRESET": "smoke", "SEEDS": "0 1", "JOBS": jobs, "FAKE_OMP_LOG": str(tmp_path / "omp.txt")}
    p = train_sh(env)
    assert p.returncode == 0, p.stderr[-3000:]
    c = calls(fake[1])
    assert c[-1][0] == "support.report" and "--out" in c[-1]
    for seed in ("0", "1"):
        assert ["rpa.py", "train"] in [x[:2] for x in c if "--seed" in x and x[x.index("--seed") + 1] == seed]
    assert set((tmp_path / "omp.txt").read_text().split()) == {omp}
    again = {**env, "RUNS": str(tmp_path / "runs2"), "FAKE_LOG": str(tmp_path / "calls2.jsonl")}
    p = train_sh(again, FAKE_FAIL=r"^rpa.py train .*--seed 1 .*/rl( |$)")
    assert p.returncode == 7, (p.returncode, p.stderr[-3000:])
    assert not any(x[0] == "support.report" and "--out" in x for x in calls(tmp_path / "calls2.jsonl"))
    assert leftovers(tmp_path) == [], leftovers(tmp_path)


@pytest.mark.parametrize("jobs", ["2", "1"])
def test_one_seed_trains_in_two_lanes_at_one_thread_each(jobs, fake, synth_dir, tmp_path):
    """One seed with JOBS=2 (the default): the chain to model-free RL trains beside the environment model and
    teacher forcing, the progress look-ahead and its tau' = 0 control beside RL continued with the progress loss,
    two of Table 2's rewards beside the third and the stand-alone predictor, each call with
    OMP_NUM_THREADS=1, and every stage once, each lane in its order; JOBS=1 one stage at a time in TRAINED's
    order, the user's threads.
    A stage failing in one lane stops train.sh with its status after the other lane's stages end: nothing of the
    next step starts, no report, no .tmp. Planted bugs caught: LANES never 2 (rl waited in vain for xe_teacher); the
    three rewards in one lane (rl_success waited in vain for rl_discounted); the lanes' statuses not collected
    (RPA trained after the failure); the two evaluations one after the other (eval waited in vain for shuffled)."""
    env = {"RUNS": str(tmp_path / "runs"), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]),
           "PRESET": "cpu", "SEED": "5", "JOBS": jobs, "FAKE_OMP_LOG": str(tmp_path / "omp.txt"), "ABLATION": "1"}
    p = train_sh(env, FAKE_WAIT="rl:xe_teacher,rl_cont_progress:rpa_progress,rl_success:rl_discounted,eval:shuffled"
                 if jobs == "2" else "")
    assert p.returncode == 0, p.stderr[-3000:]
    order, everything = list(trainings(fake[1])), TRAINED + ["rl_global", "rl_success", "rl_discounted", "rpa_plain"]
    assert sorted(order) == sorted(everything) and calls(fake[1])[-1][0] == "support.report"
    if jobs == "1":
        assert order == everything and set((tmp_path / "omp.txt").read_text().split()) == {"unset"}
        return
    assert set((tmp_path / "omp.txt").read_text().split()) == {"1"}
    for lane in (["xe_sample", "rl"], ["envmodel", "xe_teacher"], ["rpa", "rpa_zeros"], ["rpa_untrained", "rl_cont"],
                 ["rpa_progress", "rpa_progress_zeros"], everything[11:13], everything[13:]):
        assert [n for n in order if n in lane] == lane
    for step, after in ((everything[:4], everything[4:]), (everything[:8], everything[8:]),
                        (everything[:11], everything[11:])):  # four steps
        assert max(map(order.index, step)) < min(map(order.index, after)), order
    again = {**env, "RUNS": str(tmp_path / "runs2"), "FAKE_LOG": str(tmp_path / "calls2.jsonl")}
    p = train_sh(again, FAKE_FAIL=r"^rpa.py train .*/rl( |$)")
    run = tmp_path / "runs2" / "cpu-geometry-s5"
    assert p.returncode == 7, (p.returncode, p.stderr[-3000:])
    assert (run / "xe_teacher" / "done.json").exists() and not (run / "rl" / "done.json").exists()
    assert [c for c in calls(tmp_path / "calls2.jsonl") if "rpa" in c or c[0] == "support.report"] == []
    assert not (run / "rpa").exists() and leftovers(tmp_path) == [], leftovers(tmp_path)


FAILS = [  # (the call that fails, the file its stage would have written, the call made again by the rerun)
    (r"^support.r2r_tools eval --agent random --split val_seen", "baseline_random_val_seen.json",
     "support.r2r_tools eval --agent random --split val_seen"),
    (r"^rpa.py train .*/rl( |$)", "rl/done.json", "rpa.py train rl --resume"),
    (r"^rpa.py train .*--imagination zeros", "rpa_zeros/done.json", "rpa.py train rpa_zeros --resume"),
    (r"^rpa.py eval .*--shuffle-instructions", "eval/rpa_last_val_unseen.shuffled.metrics.json", "rpa.py eval"),
    (r"^infer_numpy.py .*val_unseen", "eval/numpy_rpa_best_val_unseen.metrics.json", "infer_numpy.py"),
    (r"^support.parity .*val_unseen", "eval/numpy_rpa_best_val_unseen.parity.json", "support.parity"),
    (r"^support.report", "results.md", "support.report"),
]


@pytest.mark.parametrize("fail, output, rerun", FAILS, ids=[f[0].split()[0].strip("^") + ":" + f[1] for f in FAILS])
def test_a_failing_stage_stops_train_sh_with_its_status_and_leaves_no_tmp(fail, output, rerun, fake, synth_dir,
                                                                          tmp_path):
    """The failing call is the last one made, train.sh exits 7 as it did, its stage's file and .tmp are absent;
    the rerun resumes there (a training run with --resume) and finishes without redoing finished stages.
    Planted bugs caught: the old baselines loop, `[ -f "$out" ] || { ... && mv ...; }` (went on past the
    failure); the old train() (`exit 1`, not the stage's status); stage() without its `exit` (exit 1 from mv);
    run_phase without `|| return` (done.json written for a failed run); run_phase without `--resume` (the
    rerun refused); the evaluation's failure answered with `|| say ...` (went on)."""
    env = {"RUNS": str(tmp_path / "runs"), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]),
           "PRESET": "smoke", "JOBS": "1"}  # one stage at a time: nothing may run after the failing one
    p = train_sh(env, FAKE_FAIL=fail)
    run = tmp_path / "runs" / "smoke-geometry-s0"
    made = calls(fake[1])
    assert p.returncode == 7, (p.returncode, p.stderr[-3000:])
    assert re.search(fail, " ".join(made[-1])), made[-1]  # nothing ran after the failing call
    assert "error: a fake failure" in p.stderr and not (run / output).exists()
    assert leftovers(tmp_path) == [], leftovers(tmp_path)

    again = train_sh(env)
    assert again.returncode == 0, again.stderr[-3000:]
    redone = [c for c in calls(fake[1])[len(made):] if c[:2] != ["rpa.py", "export"]]  # export: every time
    first = redone[0]
    if rerun.startswith("rpa.py train"):
        name = rerun.split()[2]
        assert os.path.basename(first[first.index("--out") + 1]) == name and "--resume" in first
        assert name + ": done, skipped" not in again.stderr and "xe_sample: done, skipped" in again.stderr
    else:
        assert " ".join(first).startswith(rerun), first
    assert (run / output).exists() and leftovers(tmp_path) == []


def test_a_stage_killed_before_its_first_checkpoint_starts_afresh(fake, synth_dir, tmp_path):
    """A stage folder with a killed run's log.jsonl and best.pt but no last.pt (killed before its first
    checkpoint): train.sh removes them, and rpa.py starts it afresh (which it refuses with them there).
    Planted bug caught: run_phase without the removal (the stage refused)."""
    env = {"RUNS": str(tmp_path / "runs"), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]),
           "PRESET": "smoke"}
    stage = tmp_path / "runs" / "smoke-geometry-s0" / "rl"
    stage.mkdir(parents=True)
    for name in ("log.jsonl", "best.pt"):
        (stage / name).write_text("killed\n")
    p = train_sh(env)
    assert p.returncode == 0, p.stderr[-3000:]
    rl = [c for c in calls(fake[1]) if c[:2] == ["rpa.py", "train"] and c[c.index("--out") + 1] == str(stage)]
    assert len(rl) == 1 and "--resume" not in rl[0]


def test_a_killed_stage_counts_its_time_up_to_its_last_checkpoint(fake, synth_dir, tmp_path):
    """done.json's seconds sum, over the runs of a stage, each killed run's time from its start (DIR/started)
    to its last checkpoint, and the finished run's whole time; a run killed before a new checkpoint adds
    nothing. The kills are the fake's failures after it writes last.pt; their times are set by hand (a run
    1,000 s long, then one killed before a new checkpoint). Planted bugs caught: the old run_phase (the killed
    runs' time lost: no wall_s after the kills); the difference added when negative (seconds below 1,000); started kept."""
    env = {"RUNS": str(tmp_path / "runs"), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]),
           "PRESET": "smoke", "JOBS": "1"}
    stage = tmp_path / "runs" / "smoke-geometry-s0" / "rl"
    fail = r"^rpa.py train .*/rl( |$)"
    assert train_sh(env, FAKE_FAIL=fail).returncode == 7
    checkpoint = (stage / "last.pt").stat().st_mtime
    (stage / "started").write_text("%d\n" % (checkpoint - 1000))  # the killed run started 1,000 s earlier
    assert train_sh(env, FAKE_FAIL=fail).returncode == 7
    assert int((stage / "wall_s").read_text()) == 1000  # counted when the stage resumed
    started = int((stage / "started").read_text())
    os.utime(stage / "last.pt", (started - 50, started - 50))  # this run made no checkpoint of its own
    p = train_sh(env)
    assert p.returncode == 0, p.stderr[-3000:]
    assert 1000 <= json.load(open(stage / "done.json"))["seconds"] <= 1000 + 300
    assert not (stage / "started").exists()


@pytest.mark.skipif(os.path.isfile(os.path.join(ROOT, "data", "r2r", "connectivity", "scans.txt")),
                    reason="data/r2r is there: train.sh downloads nothing")
def test_a_failed_download_stops_train_sh(fake, tmp_path):
    """R2R_DATA unset and no data/r2r: a failing download stops train.sh before any stage. Planted bug caught:
    the old `download && export R2R_DATA=...` (set -e ignores a failure left of &&): the stages ran."""
    env = {"RUNS": str(tmp_path / "runs"), "PYTHON": fake[0], "FAKE_LOG": str(fake[1]), "PRESET": "smoke",
           "FAKE_FAIL": "^support.r2r_tools download"}
    p = train_sh(env)
    assert p.returncode == 7 and [c[:2] for c in calls(fake[1])] == [["support.r2r_tools", "download"]], p.stderr[-3000:]
    assert not (tmp_path / "runs").exists()


# ----------------------------------------------------------------------------------------------------------
# A real stage that fails


def test_baselines_on_data_naming_a_missing_scan_stop_train_sh(synth_dir, tmp_path):
    """The real env_r2r.py on data whose scans.txt and val_seen name a scan with no graph file: the first
    baseline's one error line, its exit status 2, no baseline file, no .tmp, no training started. Planted bug
    caught: the old baselines loop (`[ -f "$out" ] || { ... | tail -n 1 > "$out.tmp" && mv ...; }`): three error
    lines, three .tmp files left, and train.sh went on to train."""
    with open(os.path.join(synth_dir, "connectivity", "scans.txt"), "a") as f:
        f.write("missingScan\n")
    split = os.path.join(synth_dir, "R2R_val_seen.json")
    tasks = json.load(open(split))
    json.dump(tasks + [{**tasks[0], "scan": "missingScan", "path_id": 99}], open(split, "w"))
    env = {"RUNS": str(tmp_path / "runs"), "R2R_DATA": synth_dir, "PRESET": "smoke", "PYTHON": sys.executable}
    p = train_sh(env)
    run = tmp_path / "runs" / "smoke-geometry-s0"
    errors = [line for line in p.stderr.splitlines() if line.startswith("error: ")]
    assert p.returncode == 2 and len(errors) == 1 and "missingScan" in errors[0], p.stderr
    assert list(run.glob("baseline_*")) == [] and leftovers(tmp_path) == [] and not (run / "xe_sample").exists()

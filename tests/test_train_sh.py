"""train.sh as a user runs it, in real processes, in seconds: every bad setting is refused before any work (one
line, exit 2); a failing stage stops it with that stage's exit status and leaves no .tmp file; a rerun skips what
is done and resumes what was killed; RPA's two controls train from RPA's start for as many iterations.

Most tests run train.sh with PYTHON=<a fake python> (FAKE below), which logs every call and fakes each step in a
moment, so they check train.sh's own logic; one runs the real env_r2r.py on data that names a missing scan.
The end-to-end run on the real code is tests/test_pipeline.py (slow)."""
import json
import os
import pathlib
import re
import stat
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SETTINGS = ("PRESET", "FEATURES", "SEED", "SEEDS", "DEVICE", "ABLATION", "CONT_ITERS", "EVAL_LIMIT", "RUNS",
            "R2R_DATA", "PYTHON", "FAKE_LOG", "FAKE_FAIL", "JOBS", "OMP_NUM_THREADS", "FAKE_OMP_LOG", "FAKE_WAIT")
TRAINED = ["xe_sample", "rl", "envmodel", "xe_teacher", "rpa", "rpa_zeros", "rpa_untrained", "rl_cont"]  # JOBS=1
EVALUATED = {"xe_teacher", "xe_sample", "rl", "rl_cont", "rpa", "rpa_zeros", "rpa_untrained"}

FAKE = '''#!{python}
"""PYTHON for train.sh: appends each call's arguments to $FAKE_LOG and fakes the step in a moment; the set-up's
import check passes, other `-c` code runs for real. The call whose arguments, joined by spaces, match the regular
expression $FAKE_FAIL prints a line and fails with exit status 7 (a training run leaves its last.pt first, as
a killed one does). With $FAKE_WAIT=A:B,C:D..., call A waits (up to a minute) until call B has started, and fails
with exit status 9 if it never does: a training run is named by its folder, `rpa.py eval` eval or shuffled."""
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
        for _ in range(600):
            if os.path.exists(os.environ["FAKE_LOG"] + ".started." + other):
                break
            time.sleep(0.1)
        else:
            sys.stderr.write("error: %s never started beside %s\\n" % (other, me))
            sys.exit(9)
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


def train_sh(env, **settings):
    env = {**{k: v for k, v in os.environ.items() if k not in SETTINGS}, **env, **settings}
    return subprocess.run(["bash", os.path.join(ROOT, "train.sh")], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)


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


def tree(folder):
    return sorted(str(p.relative_to(folder)) for p in pathlib.Path(folder).rglob("*"))


def assert_no_work(tmp_path, before, log):
    """Nothing was written under tmp_path (the RUNS folder, the data, the fake's call log: no python was
    started, so no set-up, download, baseline or training)."""
    assert not log.exists(), "python was started: %s" % calls(log)
    assert tree(tmp_path) == before


@pytest.mark.parametrize("setting, says", BAD, ids=["%s=%s" % kv for s, _ in BAD for kv in list(s.items())[-1:]])
def test_a_bad_setting_is_refused_before_any_work(setting, says, fake, synth_dir, tmp_path):
    """Planted bugs caught, one at a time: each check of train.sh's settings block removed (FEATURES' file,
    repeated seeds, CONT_ITERS, EVAL_LIMIT, an empty RUNS, RUNS in the data folder, RUNS' writable folder,
    R2R_DATA): that setting's cases reach the fake python, or a later error that is not one line of exit 2;
    `set -f` removed: SEEDS="*" became the file names of the checkout."""
    (tmp_path / "file").write_text("not a folder")
    (tmp_path / "folder").mkdir()
    fill = lambda s: s.format(tmp=tmp_path, data=synth_dir)  # noqa: E731
    env = {"RUNS": str(tmp_path / "runs"), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]),
           "PRESET": "smoke"}
    before = tree(tmp_path)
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
    before = tree(tmp_path)
    try:
        refused(train_sh(env), "FEATURES=" if what == "features" else "RUNS=")
    finally:
        locked.chmod(0o700)
        (locked / "feat.tsv").chmod(0o600)
    assert_no_work(tmp_path, before, fake[1])


# ----------------------------------------------------------------------------------------------------------
# The stages, on the fake python


def test_the_stages_their_arguments_and_a_rerun_that_skips_them(fake, synth_dir, tmp_path):
    """The cpu preset's chain; rpa_zeros and rpa_untrained train from RPA's start with RPA's arguments and
    iterations (rpa_zeros: --imagination zeros, rpa_untrained: --imagination untrained and no --envmodel), and
    are evaluated; a rerun starts no stage again. Planted bugs caught: rpa_untrained given --envmodel; a control
    without "${CONT[@]}"; a control left out of the evaluated names; a stage no longer skipped when done; a later
    invocation's evaluation log written over the first's (ABLATION=predictor on a finished seed)."""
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

    n = len(calls(fake[1]))
    again = train_sh(env)
    assert again.returncode == 0, again.stderr[-3000:]
    later = [c[:2] for c in calls(fake[1])[n:]]
    assert later == [["rpa.py", "export"], ["support.report", run.as_posix()]], later  # nothing else runs again
    assert all("%s: done, skipped" % name in again.stderr for name in TRAINED)
    machines = (run / "machines.txt").read_text().splitlines()  # one line per invocation: its time and CPU
    assert len(machines) == 2 and all(re.match(r"^\d{4}-\d\d-\d\dT\S+Z .+, %d cores, OMP_NUM_THREADS=1$" % (
        os.cpu_count()), m) for m in machines), machines  # every core, not nproc's OMP_NUM_THREADS
    log = run / "eval" / "log.txt"
    first = log.read_text()
    assert train_sh({**env, "ABLATION": "predictor"}).returncode == 0  # a later invocation evaluates rpa_plain
    after = log.read_text()
    assert after.startswith(first) and len(after) > len(first)


def test_settings_at_their_limits_are_accepted(fake, synth_dir, tmp_path):
    """Two seeds at the ends of their range (one written 007), the largest CONT_ITERS, EVAL_LIMIT=0, both
    ablations and a ResNet file: every stage runs, then the report over the seeds."""
    (tmp_path / "my feat.tsv").write_text("x")
    env = {"RUNS": str(tmp_path / "runs"), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]),
           "PRESET": "smoke", "SEEDS": " 007\t999999999 ", "CONT_ITERS": "10000000", "EVAL_LIMIT": "0",
           "ABLATION": "rewards predictor", "FEATURES": "resnet:%s" % (tmp_path / "my feat.tsv")}
    p = train_sh(env)
    assert p.returncode == 0, p.stderr[-3000:]
    runs = ["smoke-resnet-my_feat-s7", "smoke-resnet-my_feat-s999999999"]
    assert sorted(os.listdir(tmp_path / "runs")) == sorted(runs + ["smoke-resnet-my_feat"])
    c = calls(fake[1])
    assert c[-1] == (["support.report"] + [str(tmp_path / "runs" / r) for r in runs]
                     + ["--out", str(tmp_path / "runs" / "smoke-resnet-my_feat")])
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
    teacher forcing, two of Table 2's rewards beside the third and the stand-alone predictor, each call with
    OMP_NUM_THREADS=1, and every stage once, each lane in its order; JOBS=1 one stage at a time in TRAINED's
    order, the user's threads.
    A stage failing in one lane stops train.sh with its status after the other lane's stages end: nothing of the
    next step starts, no report, no .tmp. Planted bugs caught: LANES never 2 (rl waited in vain for xe_teacher); the
    three rewards in one lane (rl_success waited in vain for rl_discounted); the lanes' statuses not collected
    (RPA trained after the failure); the two evaluations one after the other (eval waited in vain for shuffled)."""
    env = {"RUNS": str(tmp_path / "runs"), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]),
           "PRESET": "smoke", "SEED": "5", "JOBS": jobs, "FAKE_OMP_LOG": str(tmp_path / "omp.txt"), "ABLATION": "1"}
    p = train_sh(env, FAKE_WAIT="rl:xe_teacher,rl_success:rl_discounted,eval:shuffled" if jobs == "2" else "")
    assert p.returncode == 0, p.stderr[-3000:]
    order, everything = list(trainings(fake[1])), TRAINED + ["rl_global", "rl_success", "rl_discounted", "rpa_plain"]
    assert sorted(order) == sorted(everything) and calls(fake[1])[-1][0] == "support.report"
    if jobs == "1":
        assert order == everything and set((tmp_path / "omp.txt").read_text().split()) == {"unset"}
        return
    assert set((tmp_path / "omp.txt").read_text().split()) == {"1"}
    for lane in (["xe_sample", "rl"], ["envmodel", "xe_teacher"], ["rpa", "rpa_zeros"], ["rpa_untrained", "rl_cont"],
                 everything[8:10], everything[10:]):
        assert [n for n in order if n in lane] == lane
    for step, after in ((everything[:4], everything[4:]), (everything[:8], everything[8:])):  # three steps
        assert max(map(order.index, step)) < min(map(order.index, after)), order
    again = {**env, "RUNS": str(tmp_path / "runs2"), "FAKE_LOG": str(tmp_path / "calls2.jsonl")}
    p = train_sh(again, FAKE_FAIL=r"^rpa.py train .*/rl( |$)")
    run = tmp_path / "runs2" / "smoke-geometry-s5"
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

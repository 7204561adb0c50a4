"""No output of any CLI may be, or lie inside, anything the command reads (its checkpoint or export, the data
folder, the feature cache, a ResNet file), compared as resolved real paths; and `rpa.py train --out` starts
afresh only in a folder that holds no work of a run (no best.pt, no rows in log.jsonl) and nothing else but
train.sh's and temporary files. Every case runs the real CLI in a subprocess and compares the hashes of every file before and after:
a refusal is one line "error: ...", exit 2, and no file changed (docs/reliability.md lists each case)."""
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

import conftest
import rpa

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SMOKE = ["--preset", "smoke", "--batch-size", "4", "--iters", "4", "--ckpt-every", "2", "--val-every", "2", "--quiet"]


def cli(script, *args):
    return subprocess.run(conftest.command(script, *args), capture_output=True, text=True, cwd=ROOT, timeout=300)


def refused(p, says):
    """One error line (after any progress lines), naming the cause; exit 2; no traceback."""
    errors = [x for x in p.stderr.splitlines() if x.startswith("error: ")]
    assert p.returncode == 2 and len(errors) == 1 and p.stderr.strip().splitlines()[-1] == errors[0], \
        (p.returncode, p.stderr[-2000:])
    assert "Traceback" not in p.stderr and says in errors[0], errors[0]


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


def assert_refused_untouched(p, says, *folders, before):
    refused(p, says)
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
def test_an_output_in_the_data_folder_is_refused(case, made):
    """Planted bugs caught: check_output without its "lies in" rule (every case; the overwrites went through
    with exit 0); rpa.py eval's outputs checked against the checkpoints only (the rpa cases); env_r2r.py eval
    checked against the task files only (scans.txt); infer_numpy.py against its export only (the graph)."""
    script, args = DATA_CASES[case]
    before = hashes(made["data"])
    p = cli(script, *args(made["data"], made["ckpt"], made["npz"]))
    assert_refused_untouched(p, "which this command reads", made["data"], before=before)
    assert not os.path.exists(os.path.join(made["data"], "runs"))


def test_an_output_in_the_feature_cache_is_refused(made, tmp_path):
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
        assert_refused_untouched(cli(script, *args), "which this command reads", made["cache"], made["data"],
                                 before=before)
    assert not os.path.exists(os.path.join(made["cache"], "run"))


def test_an_output_onto_the_resnet_file_is_refused(made, tmp_path):
    """`--features resnet:PATH --out PATH`. Planted bug caught: env_r2r.inputs_of without the ResNet file."""
    tsv = tmp_path / "resnet.tsv"
    tsv.write_text("synthA\ta0\t640\t480\t60\tAAAA\n")
    before = hashes(str(tmp_path))
    p = cli("rpa.py", "eval", made["ckpt"], "--data-dir", made["data"], "--features", "resnet:%s" % tsv,
            "--out", tsv)
    assert_refused_untouched(p, "is an input", str(tmp_path), before=before)


def test_a_symlink_or_dotdot_into_the_data_folder_is_refused(made, tmp_path):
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
        p = cli(script, *args)
        assert_refused_untouched(p, "this command", D, str(tmp_path), before=before)


# ----------------------------------------------------------------------------------------------------------
# rpa.py train --out: a new, empty or run folder, and no other run's work replaced


def train(made, out, *extra):
    return cli("rpa.py", "train", "--phase", "xe", "--data-dir", made["data"], *SMOKE, "--out", out, *extra)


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
def test_train_into_a_folder_that_is_not_its_own_is_refused(case, made, tmp_path):
    """Planted bugs caught: the check of foreign files removed (a user's own file); Run.check_restart
    removed (every log.jsonl / best.pt case: replaced, exit 0)."""
    plant, extra, says = TRAIN_CASES[case]
    out = str(tmp_path / "run")
    os.makedirs(out)
    plant(made, out)
    before = hashes(out)
    assert_refused_untouched(train(made, out, *extra), says, out, before=before)
    assert not os.path.exists(os.path.join(out, "last.pt"))


def test_a_run_killed_before_its_first_checkpoint_is_refused_then_starts_afresh_once_cleared(made, tmp_path):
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
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1800)
    assert_refused_untouched(p, "holds log.jsonl and best.pt " + HELD, out, before=before)
    os.remove(log)
    os.remove(os.path.join(out, "best.pt"))
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1800)
    assert p.returncode == 0, p.stderr[-2000:]
    assert [json.loads(x)["iteration"] for x in open(log)] == list(range(1, 41))
    whole = str(tmp_path / "whole")
    p = subprocess.run(cmd[:-1] + [whole], cwd=ROOT, capture_output=True, text=True, timeout=1800)
    assert p.returncode == 0, p.stderr[-2000:]
    assert open(log).read() == open(os.path.join(whole, "log.jsonl")).read()  # the same run as one never killed

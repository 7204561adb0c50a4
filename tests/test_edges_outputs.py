"""No output ever replaces what a user has (issue 40, items 1, 5, 7): every writer against a special file that is not a
stream, /dev/null, the data folder, the feature cache, an existing checkpoint or export, another run's folder and a
record; an export whose __meta__ is out of the flags' bounds; a feature-cache file that holds a zip. Each refusal is one
line, exit 2, with every input, the data folder and every other run's folder unchanged (hashes)."""
import json
import hashlib
import os
import shutil
import stat
import subprocess

import numpy as np
import pytest

import conftest
import env_r2r as E
import infer_numpy as N
import rpa

ROOT = conftest.ROOT
SMOKE = ["--preset", "smoke", "--batch-size", "4", "--iters", "4", "--ckpt-every", "2", "--val-every", "2", "--quiet"]


def cli(script, *args):
    return subprocess.run(conftest.command(script, *args), capture_output=True, text=True, cwd=ROOT, timeout=120)


def refused(p, says):
    """One error line, naming the cause; exit 2; no traceback."""
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: "), (p.returncode, p.stderr[-2000:])
    assert says in lines[0], lines[0]


def hashes(*folders):
    """{path: sha256} of every file under the folders but a run's .lock (it names the process that last held it)."""
    return {os.path.join(r, n): hashlib.sha256(open(os.path.join(r, n), "rb").read()).hexdigest()
            for folder in folders for r, _, names in os.walk(folder) for n in names if n != ".lock"}


WRITERS = {  # name: (script, argv given the data folder D, the checkpoint C, the export M and the output O)
    "rpa eval --out": ("rpa.py", lambda D, C, M, O: ["eval", C, "--data-dir", D, "--limit", "2", "--out", O]),
    "rpa eval --out-dir": ("rpa.py", lambda D, C, M, O: ["eval", C, "--data-dir", D, "--limit", "2", "--out-dir",
                                                         os.path.dirname(O)]),
    "rpa export": ("rpa.py", lambda D, C, M, O: ["export", C, O]),
    "infer_numpy --out": ("infer_numpy.py", lambda D, C, M, O: [M, "--data-dir", D, "--limit", "2", "--out", O]),
    "r2r_tools eval --out": ("support.r2r_tools", lambda D, C, M, O: ["--data-dir", D, "eval", "--agent", "stop",
                                                                      "--out", O]),
}
# target: (the output O given the fixture's paths, what the error says); --out-dir writes a file into O's folder
TARGETS = {
    "fifo": (lambda m: m["fifo"], "not a regular file"),
    "data folder": (lambda m: os.path.join(m["data"], "R2R_val_unseen.json"), "the project's data"),
    "feature cache": (lambda m: m["cached"], "the project's data"),
    "a checkpoint": (lambda m: m["copy_pt"], "is a checkpoint of rpa.py"),
    "an export": (lambda m: m["copy_npz"], "is an export of rpa.py"),
    "another run's folder": (lambda m: os.path.join(m["other"], "new.json"), "a run folder or record"),
    "a record": (lambda m: os.path.join(m["record"], "new.json"), "a run folder or record"),
}


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """Synthetic data, a smoke xe run and its export; a copy of each in a plain folder; another run's folder (log.jsonl
    and last.pt), a record (record.json) and a FIFO. R2R_DATA points at the synthetic data, as a user's would."""
    root = tmp_path_factory.mktemp("edges")
    data = conftest.write_synthetic(root / "r2r")
    xe = str(root / "xe")
    assert rpa.main(["train", "--phase", "xe", "--out", xe, "--data-dir", data, *SMOKE]) == 0
    ckpt, npz = os.path.join(xe, "last.pt"), str(root / "exp" / "xe.npz")
    plain, other, record = (root / n for n in ("plain", "other", "record"))
    for d in (plain, other, record, root / "exp"):
        d.mkdir()
    assert rpa.main(["export", ckpt, npz]) == 0
    shutil.copy(ckpt, plain / "mine.pt")
    shutil.copy(npz, plain / "mine.npz")
    shutil.copy(ckpt, other / "last.pt")
    (other / "log.jsonl").write_text('{"iteration": 1}\n')
    (record / "record.json").write_text("{}")
    os.mkfifo(root / "fifo")
    cache = os.environ["R2R_CACHE"]
    cached = sorted(os.path.join(r, n) for r, _, ns in os.walk(cache) for n in ns if n.endswith(".npy"))
    return {"root": str(root), "data": data, "xe": xe, "ckpt": ckpt, "npz": npz, "cache": cache, "cached": cached[0],
            "copy_pt": str(plain / "mine.pt"), "copy_npz": str(plain / "mine.npz"), "other": str(other),
            "record": str(record), "fifo": str(root / "fifo")}


def everything(m):
    """{path: sha256} of every input, the data folder, the cache and every run folder (not the FIFO: never opened)."""
    return hashes(m["data"], m["cache"], m["xe"], m["other"], m["record"], os.path.join(m["root"], "plain"),
                  os.path.dirname(m["npz"]))


@pytest.mark.parametrize("target", TARGETS)
@pytest.mark.parametrize("writer", WRITERS)
def test_no_writer_replaces_what_a_user_has(made, writer, target, monkeypatch):
    """Each writer, each target: one line, exit 2, every file unchanged, the FIFO still a FIFO (never opened: opening
    it for writing would block). Planted bugs caught: check_output without its FIFO rule (the command blocks, then
    times out), without the data rule (a command that does not read the data folder: export into it), without the
    checkpoint/export rule, without the run-folder rule."""
    script, argv = WRITERS[writer]
    out, says = TARGETS[target]
    o = out(made)
    if writer == "rpa eval --out-dir" and target in ("fifo", "a checkpoint", "an export"):
        pytest.skip("--out-dir names a folder; its file names are the command's")
    monkeypatch.setenv("R2R_DATA", made["data"])
    before = everything(made)
    p = cli(script, *argv(made["data"], made["ckpt"], made["npz"], o))
    refused(p, says)
    assert everything(made) == before
    assert stat.S_ISFIFO(os.stat(made["fifo"]).st_mode)


@pytest.mark.parametrize("writer", WRITERS)
def test_dev_null_is_written_as_a_stream(made, writer):
    """/dev/null is an output (a stream): exit 0, and it is still a character device. Planted bug caught: atomic_save
    renaming its temp file over the stream (as root /dev/null became a regular file; else "cannot write")."""
    if writer == "rpa eval --out-dir":
        pytest.skip("--out-dir names a folder")
    script, argv = WRITERS[writer]
    before = everything(made)
    p = cli(script, *argv(made["data"], made["ckpt"], made["npz"], os.devnull))
    assert p.returncode == 0, p.stderr[-2000:]
    assert stat.S_ISCHR(os.stat(os.devnull).st_mode)
    assert everything(made) == before


def test_an_export_beside_its_checkpoint_is_replaced_by_a_new_export(made, tmp_path):
    """train.sh re-exports RUN/rpa/best.pt onto RUN/rpa/best.npz: the run folder of the checkpoint read is the command's
    own, for an export; a checkpoint there is never replaced. Planted bug caught: the checkpoint rule for exports too."""
    run = tmp_path / "run"
    shutil.copytree(made["xe"], run)
    assert rpa.main(["export", str(run / "last.pt"), str(run / "last.npz")]) == 0
    assert rpa.main(["export", str(run / "last.pt"), str(run / "last.npz")]) == 0
    assert N.load_export(str(run / "last.npz"))[1]["phase"] == "xe"
    p = cli("rpa.py", "export", run / "last.pt", run / "best.pt")
    refused(p, "is a checkpoint of rpa.py")


@pytest.mark.parametrize("field, value", [("max_steps", 10 ** 9), ("depth", 10 ** 6), ("hidden", 1 << 20), ("J", 6)])
def test_an_export_meta_out_of_the_flags_bounds_is_refused(tmp_path, field, value):
    """__meta__ values bounded as rpa.py's flags bound them (max_steps 1000, depth 20, J 5, sizes 16384): one line, exit
    2, at once (it ran for minutes). Planted bug caught: SIZES without its upper bounds (the max_steps case ran)."""
    from support import bench, runs
    runs.export(bench.random_agent(["<PAD>", "<UNK>", "<EOS>", "go"], E.GEOMETRY_DIM, "smoke", "xe")[1], str(tmp_path / "m.npz"))
    N.load_export(str(tmp_path / "m.npz"))  # valid as exported
    flat = dict(np.load(str(tmp_path / "m.npz")))
    meta = json.loads(str(flat.pop("__meta__")[()]))
    meta["config"][field] = value
    path = str(tmp_path / "bad.npz")
    np.savez(path, __meta__=np.array(json.dumps(meta)), **flat)
    with pytest.raises(E.DataError, match="bad config"):
        N.load_export(path)


def test_a_feature_cache_file_that_holds_a_zip_is_recomputed(synth_dir, tmp_path):
    """A cache file that is not a plain .npy of the scan's shape (here a zip, as an .npz) is recomputed and repaired.
    Planted bug caught: np.load of the cache (a zip loads as an NpzFile: AttributeError on .shape)."""
    cache = tmp_path / "cache"
    world, _, _ = E.load(synth_dir, "val_unseen", features="none")
    path = E.geometry_cache_path(str(cache), world.scans[0], world.graph[world.scans[0]])
    os.makedirs(os.path.dirname(path))
    np.savez(open(path, "wb"), a=np.zeros(3))
    w2, _, _ = E.load(synth_dir, "val_unseen", cache_dir=str(cache))
    fresh, _, _ = E.load(synth_dir, "val_unseen", cache_dir=str(tmp_path / "fresh"))
    assert np.array_equal(w2.feats, fresh.feats)
    assert np.load(path).shape == (world.n_of[0], E.N_VIEWS, E.GEOMETRY_DIM)

"""support/report.py at its edges (issue 40): it writes only into a folder of its own or the one run it reports
alone, never replaces a record's file with a placeholder, refuses a record.json or a log row it cannot read in one
line naming the file and the field or line, and answers Ctrl-C in one line, exit 130. Records are copied from
results/ into tmp_path: results/ is never written."""
import copy
import hashlib
import json
import os
import shutil
import subprocess

import pytest

import conftest
from support import report, runs

RESULTS = os.path.join(conftest.ROOT, "results")


def copy_record(root, name):
    return shutil.copytree(os.path.join(RESULTS, name), os.path.join(str(root), name))


def hashes(root):
    """Every folder and every file's bytes under root: what a refused command must leave as it was."""
    out = []
    for d, dirs, files in os.walk(root):
        out += [(os.path.relpath(os.path.join(d, x), root), None) for x in dirs]
        for f in files:
            with open(os.path.join(d, f), "rb") as fh:
                out.append((os.path.relpath(os.path.join(d, f), root), hashlib.sha256(fh.read()).hexdigest()))
    return sorted(out, key=str)


def refused(capsys, argv, root, *words):
    """report.main(argv) is one line "error: ..." holding each of words, exit 2, and nothing under root changed."""
    before = hashes(root)
    capsys.readouterr()
    rc = report.main(argv)
    out, err = capsys.readouterr()
    assert rc == 2 and out == "" and err.startswith("error: ") and err.count("\n") == 1, (rc, out, err)
    for w in words:
        assert w in err, err
    assert hashes(root) == before


def write_rows(path, rows):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write("".join(json.dumps(r) + "\n" for r in rows))


# ----------------------------------------------------------------------------------------------------------
# The report's folder


def test_an_out_onto_a_run_it_reads_or_any_other_run_or_record_is_refused(tmp_path, capsys):
    """The report over seeds 0 and 1 with --out seed 1 (it overwrote seed 1's results.md, results.json and plots),
    or inside it; --out another record, or a train.sh run folder, or an rpa.py run folder; seed 0 alone into seed 1
    or into a folder inside seed 0; through a link; the default folder of several when it is a run folder; --record
    into a record: each refused, one line naming the folder and why, nothing written. The default folder over the
    two records is written, its cells the records' metrics. Planted bug caught: own_folder returning out unchecked
    (every refusal exits 0 and writes, seed 1's results.md replaced)."""
    g0, g1, v0 = (copy_record(tmp_path, n) for n in ("cpu-geometry-s0", "cpu-geometry-s1", "cpu-view-s0"))
    train_sh_run = tmp_path / "runs" / "smoke-geometry-s0"
    (train_sh_run / "rpa").mkdir(parents=True)
    (train_sh_run / "rpa" / "last.pt").write_bytes(b"")  # a name is enough: run_mark opens nothing
    rpa_run = tmp_path / "x"
    write_rows(str(rpa_run / "log.jsonl"), [{"iteration": 1}])
    os.symlink(g1, str(tmp_path / "link"))
    reads = "a folder this report reads"
    for argv, words in (
            ([g0, g1, "--out", g1], [g1 + " is " + reads]),
            ([g0, g1, "--out", os.path.join(g1, "eval", "new")], ["lies in %s, %s" % (g1, reads)]),
            ([g0, g1, "--out", str(tmp_path / "link")], ["link is " + reads]),
            ([g0, g1, "--out", v0], [v0, "a run folder or record (it holds record.json)"]),
            ([g0, g1, "--out", str(train_sh_run)], ["(it holds rpa/last.pt)"]),
            ([g0, g1, "--out", str(rpa_run / "sub")], ["lies in %s, a run folder or record (it holds log.jsonl)"
                                                       % rpa_run]),
            ([g0, "--out", g1], [g1, "(it holds record.json)"]),
            ([g0, "--out", os.path.join(g0, "sub")], ["lies in %s, %s" % (g0, reads)]),
            ([g0, "--record", os.path.join(v0, "new")], ["lies in %s, a run folder or record" % v0])):
        refused(capsys, argv, str(tmp_path), *words)
    stem = tmp_path / "cpu-geometry"
    (stem / "xe_teacher").mkdir(parents=True)
    write_rows(str(stem / "xe_teacher" / "log.jsonl"), [{"iteration": 1}])
    refused(capsys, [g0, g1], str(tmp_path), str(stem), "(it holds xe_teacher/log.jsonl)")

    shutil.rmtree(stem)
    assert report.main([g0, g1, "--commit", "abc"]) == 0
    with open(stem / "results.json") as f:
        cell = next(r for r in json.load(f)["table1"] if r["name"] == "rpa")["ours"]["last"]["val_unseen"]
    for one, run in zip(cell["per_seed"], (g0, g1)):
        with open(os.path.join(run, "eval", "rpa_last_val_unseen.metrics.json")) as f:
            assert one["metrics"] == json.load(f)
    assert sorted(os.listdir(stem)) == ["differences.png", "envmodel_loss.png", "episode.png", "results.json",
                                        "results.md", "study.png", "val_sr.png"]


# ----------------------------------------------------------------------------------------------------------
# A record reported alone


def test_a_record_reported_alone_keeps_its_own_episode_png_and_its_numbers(tmp_path, capsys):
    """The report of the record results/cpu-view-s0 into itself (it replaced the committed 54 KB episode.png, drawn
    from the run's trajectories, with a 'not run' placeholder): every file of the record that it cannot draw stays
    byte for byte, and results.json equals the committed one but for the command and the paths.
    A record without episode.png gets none, and results.md no picture of it. Planted bugs caught: figures() writing
    its placeholder into a record (episode.png's bytes change); an old record's last NumPy check read as equal
    (results.json differs from the committed one)."""
    rec = copy_record(tmp_path, "cpu-view-s0")
    with open(os.path.join(rec, "episode.png"), "rb") as f:
        picture = f.read()
    assert len(picture) > 50000  # the committed picture, not a placeholder
    out = subprocess.run(conftest.command("support.report", rec), cwd=conftest.ROOT, capture_output=True, text=True)
    assert out.returncode == 0 and out.stderr == "", out.stderr
    with open(os.path.join(rec, "episode.png"), "rb") as f:
        assert f.read() == picture
    with open(os.path.join(rec, "results.json")) as f:
        ours = json.load(f)
    with open(os.path.join(RESULTS, "cpu-view-s0", "results.json")) as f:
        committed = json.load(f)
    assert ours["plots"] == {"envmodel_loss.png": "ok", "val_sr.png": "ok", "episode.png": (
        "not run: no eval/rpa_best_val_unseen.results.json; the record's own episode.png is kept")}
    for key in ("command", "commit"):
        ours.pop(key), committed.pop(key)
    assert ours == committed
    assert ours["comparisons"]["lookahead"]["headline"]["measure"] == "last checkpoint"  # validated every 250
    with open(os.path.join(rec, "results.md")) as f:
        assert "](episode.png)" in f.read()

    os.unlink(os.path.join(rec, "episode.png"))
    assert report.main([rec]) == 0
    assert not os.path.exists(os.path.join(rec, "episode.png"))
    with open(os.path.join(rec, "results.json")) as f:
        assert json.load(f)["plots"]["episode.png"].endswith(report.NO_PLACEHOLDER)
    with open(os.path.join(rec, "results.md")) as f:
        md = f.read()
    assert "](episode.png)" not in md and "](val_sr.png)" in md


def test_the_commit_a_report_names_is_dirty_for_code_alone(tmp_path):
    """A report written into results/ must not call the code that wrote it dirty (the first study's reports said
    d88517c-dirty: each report made the tree dirty for the next). report.code_commit in a small repository: clean,
    then a result changed (still clean), then a .py file changed (dirty); no repository: "". Planted bug caught: the
    pathspec dropped (the result's change made it dirty)."""
    def git(*args):
        subprocess.run(["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t", *args], check=True,
                       capture_output=True)
    assert report.code_commit(str(tmp_path)) == ""
    git("init", "-q")
    (tmp_path / "results").mkdir()
    for name, text in (("a.py", "x = 1\n"), ("train.sh", "true\n"), ("results/r.md", "1\n")):
        (tmp_path / name).write_text(text)
    git("add", ".")
    git("commit", "-q", "-m", "one")
    head = subprocess.run(["git", "-C", str(tmp_path), "describe", "--always"], capture_output=True,
                          text=True).stdout.strip()
    assert report.code_commit(str(tmp_path)) == head
    (tmp_path / "results" / "r.md").write_text("2\n")
    assert report.code_commit(str(tmp_path)) == head
    (tmp_path / "a.py").write_text("x = 2\n")
    assert report.code_commit(str(tmp_path)) == head + "-dirty"


def test_records_from_before_and_after_the_dense_validations_are_reported_apart(tmp_path, capsys):
    """Seeds whose checkpoints differ in a field that only the newer code has: one that it lacks reads as rpa.Config's
    default, what the code before it ran. A record of today's cpu preset (val_last_k 4: its stages validate densely
    at their end) beside one from before (no val_last_k: 0) is refused, one line naming the field, each record's value
    and which predates it, nothing written: their last-K measures do not combine. The fields that equal the default
    (progress false, progress_weight 1, val_last_every 50) do not stop it: the old records report together as before.
    Planted bugs caught: a lacking field compared as null (the first report refused: progress, progress_weight,
    val_last_every); val_last_k among RUN_FIELDS (the mix reported, exit 0)."""
    old, new = (copy_record(tmp_path, n) for n in ("cpu-view-s0", "cpu-view-s1"))
    path = os.path.join(new, "record.json")
    with open(path) as f:
        record = json.load(f)
    for c in record["checkpoints"].values():
        c["config"].update(progress=False, progress_weight=1.0, val_last_every=50)
    with open(path, "w") as f:
        json.dump(record, f)
    assert report.main([old, new, "--commit", "abc"]) == 0  # the defaults: the same config as the old record's
    shutil.rmtree(tmp_path / "cpu-view")
    for c in record["checkpoints"].values():
        c["config"]["val_last_k"] = 4
    with open(path, "w") as f:
        json.dump(record, f)
    refused(capsys, [old, new], str(tmp_path), "the runs' checkpoints differ in val_last_k (cpu-view-s0 0 (its "
            "checkpoint predates the field: the default), cpu-view-s1 4)")


# ----------------------------------------------------------------------------------------------------------
# What the report reads: record.json and log rows


MISSING = object()  # put(): remove the key
BEST, LAST = ("checkpoints", "rpa/best.pt"), ("checkpoints", "rpa/last.pt")
CONFIG, VALUES = BEST + ("config",), ("diagnostics", "rpa val_seen", "values")


def put(d, path, value):
    """d with the value at path (a tuple of keys) set, or removed where value is MISSING."""
    inner = d
    for k in path[:-1]:
        inner = inner[k]
    if value is MISSING:
        del inner[path[-1]]
    else:
        inner[path[-1]] = value
    return d


BAD_RECORDS = {  # case: (the path in cpu-view-s0's record.json, its new value, the field the error must name);
    # a path None: the document made a list
    "a list": (None, None, "record.json: the file is"),
    "numpy_check {}": (("numpy_check",), {}, "numpy_check.status is null"),
    "numpy_check status maybe": (("numpy_check", "status"), "maybe", 'numpy_check.status is "maybe"'),
    "numpy_check splits 5": (("numpy_check", "splits"), 5, "numpy_check.splits is 5"),
    "numpy_check last 5": (("numpy_check", "last"), 5, "numpy_check.last is 5"),
    "numpy_check last status maybe": (("numpy_check", "last"), {"status": "maybe", "splits": {}},
                                      'numpy_check.last is {"status": "maybe"'),
    "checkpoint 5": (BEST, 5, 'checkpoints["rpa/best.pt"] is 5'),
    "iteration -1": (LAST + ("iteration",), -1, 'checkpoints["rpa/last.pt"].iteration is -1'),
    "iteration true": (LAST + ("iteration",), True, 'checkpoints["rpa/last.pt"].iteration is true'),
    "iteration a string": (LAST + ("iteration",), "3", 'checkpoints["rpa/last.pt"].iteration is "3"'),
    "seed [1]": (CONFIG + ("seed",), [1], 'checkpoints["rpa/best.pt"]: its config field seed is [1]'),
    "seed -1": (CONFIG + ("seed",), -1, "--seed -1 is out of range"),
    "no seed": (CONFIG + ("seed",), MISSING, 'checkpoints["rpa/best.pt"] is'),
    "val_max huge": (CONFIG + ("val_max",), 10 ** 12, "--val-max 1000000000000 is out of range"),
    "features 3": (CONFIG + ("features",), 3, "its config field features is 3"),
    "episodes -1": (("episodes", "val_seen"), -1, "episodes.val_seen is -1"),
    "episodes 1.5": (("episodes", "val_unseen"), 1.5, "episodes.val_unseen is 1.5"),
    "episodes true": (("episodes", "val_seen"), True, "episodes.val_seen is true"),
    "diagnostics 5": (VALUES[:2], 5, 'diagnostics["rpa val_seen"] is 5'),
    "diagnostics values a list": (VALUES, [1], 'diagnostics["rpa val_seen"] is'),
    "a share of 2": (VALUES + ("share_left",), 2.0, '"rpa val_seen"].values.share_left is 2.0'),
    "a length below 0": (VALUES + ("length_mean",), -1.0, '"rpa val_seen"].values.length_mean is -1.0'),
    "a value missing": (VALUES + ("SR",), MISSING, '"rpa val_seen"].values.SR is "missing"'),
}


@pytest.fixture(scope="module")
def record_json():
    with open(os.path.join(RESULTS, "cpu-view-s0", "record.json")) as f:
        return json.load(f)


def test_a_record_json_of_the_right_keys_reports(tmp_path, record_json):
    """The record.json that BAD_RECORDS changes, alone in its folder, is a record the report reads: the refusals
    below are the changes'. No plot can be drawn from it, and none is written into it."""
    rec = tmp_path / "cpu-view-s0"
    rec.mkdir()
    (rec / "record.json").write_text(json.dumps(record_json))
    assert report.main([str(rec)]) == 0
    with open(rec / "results.json") as f:
        res = json.load(f)
    assert res["episodes"] == {"val_seen": 1021, "val_unseen": 2349} and res["numpy_check"]["status"] == "equal"
    assert sorted(os.listdir(rec)) == ["record.json", "results.json", "results.md"]


@pytest.mark.parametrize("case", sorted(BAD_RECORDS))
def test_a_record_json_with_bad_contents_is_one_line_naming_the_field(tmp_path, capsys, record_json, case):
    """record.json with the right keys but bad contents (each a traceback: numpy_check {}, a checkpoint entry 5,
    seed [1], ...): one line naming the file and the field, exit 2, nothing written. Planted bug caught: check_record
    reduced to its first check, the top-level keys (each case a TypeError, a KeyError or exit 0)."""
    path, value, words = BAD_RECORDS[case]
    d = copy.deepcopy(record_json)
    d = [d] if path is None else put(d, path, value)
    rec = tmp_path / "cpu-view-s0"
    rec.mkdir()
    (rec / "record.json").write_text(json.dumps(d))
    refused(capsys, [str(rec)], str(tmp_path), str(rec / "record.json"), words)


BAD_ROWS = {  # case: (stage, the second of three rows, what the error must name after "<log>, line 2"); each
    # refused by support/runs.py's row_problem, the one check of a row (training's resume reads logs by it too)
    "iteration true": ("rpa", {"iteration": True}, ""),
    "iteration -3": ("rpa", {"iteration": -3}, ""),
    "a loss that is a string": ("rl", {"iteration": 2, "xe": "x"}, "xe is \"x\""),
    "val a list": ("rl", {"iteration": 2, "val": [0.3]}, "val is [0.3]"),
    "val of a split a number": ("rl", {"iteration": 2, "val": {"val_unseen": 0.3}}, "val is"),
    "SR a string": ("rl", {"iteration": 2, "val": {"val_unseen": {"SR": "high"}}}, "val.val_unseen.SR is \"high\""),
    "per_action a list": ("envmodel", {"iteration": 2, "val": {"val_unseen": {"l_transition": 0.1,
                                                                              "per_action": [1]}}},
                          "val.val_unseen.per_action is [1]"),
    "per_action of a number": ("envmodel", {"iteration": 2, "val": {"val_unseen": {"per_action": {"forward": 5}}}},
                               "val.val_unseen.per_action is"),
    "n a string": ("envmodel", {"iteration": 2, "val": {"val_unseen": {"per_action": {"forward": {"n": "ten"}}}}},
                   "val.val_unseen.per_action.forward.n is \"ten\""),
}


def run_with_logs(root, stage, second):
    """A run folder of one finished stage, three log rows of which the second is given, and the RPA metrics."""
    run = os.path.join(str(root), "cpu-geometry-s0")
    write_rows(os.path.join(run, stage, "log.jsonl"), [{"iteration": 1}, second, {"iteration": 3}])
    os.makedirs(os.path.join(run, "eval"))
    for s in report.SPLITS:
        with open(os.path.join(run, "eval", "rpa_last_%s.metrics.json" % s), "w") as f:
            json.dump({"SR": 0.3, "NE": 5.0}, f)
    return run


def test_log_rows_of_the_right_types_report(tmp_path):
    """The run folder that BAD_ROWS changes reports, with a good second row: the refusals below are the rows'."""
    for stage in ("rpa", "rl", "envmodel"):
        val = {"val_unseen": {"SR": 0.3, "l_transition": 0.1, "per_action": {"forward": {"model": 0.1, "n": 3}}}}
        run = run_with_logs(tmp_path / stage, stage, {"iteration": 2, "xe": 0.5, "l_transition": 0.1, "l_reward": 0.2,
                                                      "val": val})
        assert report.main([run]) == 0
        with open(os.path.join(run, "results.json")) as f:
            assert json.load(f)["wall"]["stages"][stage]["iterations"] == 3


@pytest.mark.parametrize("case", sorted(BAD_ROWS))
def test_log_rows_of_the_wrong_type_are_one_line_naming_the_file_and_line(tmp_path, capsys, case):
    """A log row whose values are of the wrong type (each a traceback, {"iteration": true} among them, or a value
    read as no number at all): one line naming the file and the line, exit 2, nothing written; the words are those
    of runs.row_problem, the check training's read_log makes. Planted bugs caught: row_problem without its number
    check (the three strings: a traceback); without its two checks of val's shape (the four val cases)."""
    stage, second, words = BAD_ROWS[case]
    run = run_with_logs(tmp_path, stage, second)
    refused(capsys, [run], str(tmp_path), "%s, line 2" % os.path.join(run, stage, "log.jsonl"), words,
            runs.row_problem(second))


# ----------------------------------------------------------------------------------------------------------
# Ctrl-C


def test_ctrl_c_is_one_line_and_exit_130(tmp_path, capsys, monkeypatch):
    """Ctrl-C while the report draws (it was a traceback): one line "error: interrupted", exit 130, nothing written.
    Planted bug caught: main catching DataError alone (the KeyboardInterrupt escapes)."""
    run = run_with_logs(tmp_path, "rpa", {"iteration": 2})

    def interrupted(*args):
        raise KeyboardInterrupt
    monkeypatch.setattr(report, "figures", interrupted)
    before = hashes(str(tmp_path))
    capsys.readouterr()
    try:
        rc = report.main([run])
    except KeyboardInterrupt:
        pytest.fail("Ctrl-C escaped report.main: a traceback")
    out, err = capsys.readouterr()
    assert rc == 130 and out == "" and err.startswith("error: interrupted") and err.count("\n") == 1, (rc, err)
    assert hashes(str(tmp_path)) == before

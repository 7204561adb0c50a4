"""train.sh end to end and the report over it (Sec. 4: the experiments' chain XE -> RL -> RPA, its controls,
Tables 1-2): support/report.py on synthetic run directories laid out as train.sh lays them out, then the whole
pipeline, `PRESET=smoke bash train.sh` on a few scans of the real data (conftest.real_few).

SLOW: the test_train_sh_* tests share one train.sh run into a temporary RUNS folder (a minute or so on two
cores, most of it the start of its 20-odd processes), whose rl stage is killed once and resumed; they check that
every cell of the report comes from a measurement file, that the resumed stage ends as an uninterrupted one, that
a rerun skips every stage, and that ABLATION=1 adds Table 2.
They need the R2R data ($R2R_DATA). Leave them out with `-k "not train_sh"`; run only them with `-k train_sh`.
"""
import json
import os
import shutil
import stat
import subprocess
import sys
import time

import pytest
import torch

import conftest
import rpa
from support import report
from support import runs as R

ROOT = conftest.ROOT


PNG = b"\x89PNG\r\n\x1a\n"


STAGES = ("xe_teacher", "xe_sample", "rl", "rl_cont", "envmodel", "rpa", "rpa_zeros", "rpa_untrained", "rpa_progress",
          "rpa_progress_zeros", "rl_cont_progress")


def read(path):
    with open(path) as f:
        return json.load(f)


def write(path, obj):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump(obj, f)


def assert_png(path):
    """A PNG that decodes to an image of a sensible size, not just a file with the right name."""
    import matplotlib.image

    with open(path, "rb") as f:
        assert f.read(8) == PNG, path
    img = matplotlib.image.imread(path)
    assert img.ndim == 3 and img.shape[0] >= 100 and img.shape[1] >= 100, (path, img.shape)


def our_cells(results):
    """(table, row, variant, split, cell) of every cell of ours in results.json."""
    for table in ("table1", "table2"):
        for row in results[table] or []:
            for variant, splits in row["ours"].items():
                for split, cell in splits.items():
                    yield table, row["row"], variant, split, cell


def md_rows(md, title):
    """{(model, row label): [cell, ...]} of the markdown table under the heading that starts with title."""
    part = md.split("## " + title, 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in part.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and len(cells) == 2 + len(report.SPLITS) * len(report.COLUMNS) and cells[0] != "model":
            rows[(cells[0], cells[1])] = cells[2:]
    return rows


def check_md_matches_files(run, results, md):
    """Each number of ours in results.md is its measurement file's, formatted: none is typed in or lost."""
    for title, table in (("Table 1", "table1"), ("Table 2", "table2")):
        if results[table] is None:
            continue
        rows = md_rows(md, title)
        for row in results[table]:
            for variant, splits in row["ours"].items():
                label = next(k for k in rows if k[0] == row["row"] and (
                    k[1] == "ours" if variant == "measured" else k[1].startswith("ours, " + variant)))
                want = []
                for s in report.SPLITS:
                    m = read(os.path.join(run, splits[s]["source"]))
                    want += [report.fmt(m[c], c) for c in report.COLUMNS]
                assert rows[label] == want, (title, label)


# ----------------------------------------------------------------------------------------------------------
# A synthetic run directory, laid out as train.sh lays it out, over the synthetic data of conftest.py


def metrics(seed):
    """Distinct numbers per file, so that a cell read from the wrong file shows."""
    return {k: round(0.01 * seed + 0.001 * i, 6) for i, k in enumerate(("TL", "NE", "SR", "OSR", "SPL", "nDTW",
                                                                         "SDTW", "CLS"))}


def policy_log(iters=4, every=2, base=0.0):
    rows = []
    for it in range(1, iters + 1):
        row = {"iteration": it, "xe": 1.0 / it}
        if it % every == 0:
            row["val"] = {s: dict(metrics(it), SR=base + 0.1 * it + 0.01 * k) for k, s in enumerate(report.SPLITS)}
        rows.append(row)
    return rows


def save_ckpt(path, phase, iteration, **config):
    cfg = rpa.dataclasses.asdict(rpa.make_config("smoke", **config))
    os.makedirs(os.path.dirname(path), exist_ok=True)
    torch.save(dict(phase=phase, model={}, config=cfg, iteration=iteration, vocab=[], feature_dim=128, state={}), path)


# val_unseen of the synthetic data: instructions 21_0, 21_1 (scan synthB, b0 -> b1 -> b2), 22_0, 22_1
TRAJ = {"21_0": ["b0"], "21_1": ["b0", "b1", "b2"], "22_0": ["a6", "a5"], "22_1": ["a6", "a5", "a0", "a2"]}


def make_run(root, ablation=False, numpy=True):
    run = str(root)
    seed = 0
    for agent in ("shortest", "random", "stop"):
        for s in report.SPLITS:
            seed += 1
            write(os.path.join(run, "baseline_%s_%s.json" % (agent, s)), metrics(seed))
    names = ["xe_teacher", "xe_sample", "rl", "rl_cont", "rpa"] + (list(report.ABLATION_RUNS) if ablation else [])
    for k, name in enumerate(names + ["envmodel"]):
        d = os.path.join(run, name)
        os.makedirs(d)
        write(os.path.join(d, "done.json"), {"seconds": 10 + k, "final": {}})
        if name == "envmodel":
            rows = [{"iteration": it, "l_transition": 0.2 / it, "l_reward": 1.0 / it} for it in range(1, 5)]
            for r in rows[1::2]:
                r["val"] = {s: {"l_transition": 0.25 / r["iteration"], "l_reward": 1.5 / r["iteration"]}
                            for s in report.SPLITS}
            save_ckpt(os.path.join(d, "last.pt"), "envmodel", 4)
        else:
            rows = policy_log(base=0.01 * k)
            phase = {"xe_teacher": "xe", "xe_sample": "xe", "rpa": "rpa"}.get(name, "rl")
            save_ckpt(os.path.join(d, "best.pt"), phase, 4)
            save_ckpt(os.path.join(d, "last.pt"), phase, 4)
            for w in ("best", "last"):
                for s in report.SPLITS:
                    seed += 1
                    write(os.path.join(run, "eval", "%s_%s_%s.metrics.json" % (name, w, s)), metrics(seed))
        with open(os.path.join(d, "log.jsonl"), "w") as f:
            f.write("".join(json.dumps(r) + "\n" for r in rows))
    for s in report.SPLITS:
        res = [{"instr_id": i, "trajectory": [[v, 0.0, 0.0] for v in t]} for i, t in TRAJ.items()] \
            if s == "val_unseen" else [{"instr_id": "11_0", "trajectory": [["a0", 0.0, 0.0]]}]
        write(os.path.join(run, "eval", "rpa_best_%s.results.json" % s), res)
        if numpy:
            shutil.copy(os.path.join(run, "eval", "rpa_best_%s.metrics.json" % s),
                        os.path.join(run, "eval", "numpy_rpa_best_%s.metrics.json" % s))
            shutil.copy(os.path.join(run, "eval", "rpa_best_%s.results.json" % s),
                        os.path.join(run, "eval", "numpy_rpa_best_%s.results.json" % s))
    return run


def run_report(run, *args, data_dir=None):
    argv = [run, "--commit", "abc1234"] + (["--data-dir", data_dir] if data_dir else []) + list(args)
    return report.main(argv)


def test_complete_run_fills_every_cell_from_its_file(tmp_path, synth_dir, capsys):
    run = make_run(tmp_path / "smoke")
    assert run_report(run, "--strict", "--wall", "77", data_dir=synth_dir) == 0
    res = read(os.path.join(run, "results.json"))
    assert res["missing"] == []
    cells = list(our_cells(res))
    assert len(cells) == (3 * 1 + 5 * 2) * 2 and res["table2"] is None  # 3 baselines, 5 runs x best/last
    for _, _, _, _, cell in cells:
        assert cell["metrics"] == read(os.path.join(run, cell["source"]))
    rpa_row = res["table1"][-1]
    assert rpa_row["row"] == "RPA" and rpa_row["ours"]["last"]["val_unseen"]["source"] == \
        "eval/rpa_last_val_unseen.metrics.json"
    md = open(os.path.join(run, "results.md")).read()
    check_md_matches_files(run, res, md)
    assert "NumPy metrics equal PyTorch" in md and res["numpy_check"]["status"] == "equal"
    assert res["numpy_check"]["per_seed"][0]["splits"]["val_unseen"]["trajectories"] == "identical (4 episodes)"
    assert "NOT the paper's ResNet-152" in md and "**Preset:** smoke" in md and "abc1234" in md
    assert "77 s" in md and "optimistic" in md
    assert md_rows(md, "Table 1")[("Random", "paper")][report.COLUMNS.index("NE") + len(report.COLUMNS)] == "9.23"
    assert md_rows(md, "Table 1")[("Random", "paper")][report.COLUMNS.index("SR") + len(report.COLUMNS)] == "16.3"
    assert md_rows(md, "Table 1")[("RPA", "paper")] == ["8.46", "5.56", "42.9", "52.6", "–", "–", "7.22", "7.65", "24.6", "31.8", "–", "–"]  # Table 1 of the paper; SPL, nDTW not reported
    for name in ("envmodel_loss.png", "val_sr.png", "episode.png"):
        assert res["plots"][name] == "ok"
        assert_png(os.path.join(run, name))
    assert res["episode"]["instr_id"] == "21_1" and res["episode"]["SR"] == 1.0  # the first success, not 21_0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["missing"] == 0


def test_numpy_metrics_that_differ_fail_loudly(tmp_path, synth_dir, capsys):
    run = make_run(tmp_path / "smoke")
    path = os.path.join(run, "eval", "numpy_rpa_best_val_unseen.metrics.json")
    m = read(path)
    write(path, dict(m, NE=m["NE"] + 1e-12))  # within 1e-9: equal
    assert run_report(run, data_dir=synth_dir) == 0
    write(path, dict(m, NE=m["NE"] + 1e-6))
    assert run_report(run, data_dir=synth_dir) == 1
    assert "FAIL" in capsys.readouterr().err
    md = open(os.path.join(run, "results.md")).read()
    assert md.startswith("# Results") and "**FAIL" in md.split("\n## Table 1")[0]
    assert read(os.path.join(run, "results.json"))["numpy_check"]["status"] == "differ"
    write(path, m)  # the same metrics, another trajectory: still a failure
    res_path = os.path.join(run, "eval", "numpy_rpa_best_val_unseen.results.json")
    res = read(res_path)
    res[0]["trajectory"].append(["b1", 0.0, 0.0])
    write(res_path, res)
    assert run_report(run, data_dir=synth_dir) == 1


def test_partial_run_says_not_run_and_strict_exits_2(tmp_path, synth_dir, capsys):
    run = make_run(tmp_path / "smoke", numpy=False)
    shutil.rmtree(os.path.join(run, "envmodel"))
    with open(os.path.join(run, "xe_sample", "log.jsonl"), "a") as f:
        f.write('{"iteration": 5, "xe')  # killed while it wrote its log
    for p in os.listdir(os.path.join(run, "eval")):
        if p.startswith("rpa_"):
            os.remove(os.path.join(run, "eval", p))
    assert run_report(run, data_dir=synth_dir) == 0
    res = read(os.path.join(run, "results.json"))
    assert "Table 1 | RPA | best | val_unseen | SR" in res["missing"]
    assert "NumPy check | not run" in res["missing"]
    assert len(res["missing"]) == 2 * 2 * len(report.COLUMNS) + 1
    assert res["plots"]["envmodel_loss.png"].startswith("not run") and res["plots"]["episode.png"].startswith("not run")
    for name in ("envmodel_loss.png", "val_sr.png", "episode.png"):
        assert_png(os.path.join(run, name))  # a placeholder, so that results.md links to a real file
    md = open(os.path.join(run, "results.md")).read()
    rows = md_rows(md, "Table 1")
    assert [v for k, v in rows.items() if k[0] == "RPA" and k[1].startswith("ours")] == [["not run"] * 12] * 2
    assert "## Cells without a measurement" in md
    capsys.readouterr()
    assert run_report(run, "--strict", data_dir=synth_dir) == 2
    assert "cells have no measurement" in capsys.readouterr().err


def test_empty_run_directory_does_not_crash(tmp_path, synth_dir):
    run = str(tmp_path / "empty")
    os.makedirs(run)
    assert run_report(run, data_dir=synth_dir) == 0
    res = read(os.path.join(run, "results.json"))
    assert len(res["missing"]) == (3 * 1 + 5 * 2) * 2 * len(report.COLUMNS) + 1  # every cell, and the NumPy check
    assert res["preset"].startswith("unknown") and "unknown" in res["feature_note"]
    assert run_report(str(tmp_path / "nowhere")) == 2


def test_ablation_runs_add_table_2(tmp_path, synth_dir):
    run = make_run(tmp_path / "smoke", ablation=True)
    assert run_report(run, "--strict", data_dir=synth_dir) == 0
    res = read(os.path.join(run, "results.json"))
    assert [r["row"] for r in res["table2"]] == ["Global Distance", "Success", "Discounted", "Discounted & Success"]
    assert res["table2"][-1]["ours"]["best"]["val_seen"]["source"] == "eval/rl_best_val_seen.metrics.json"
    assert res["table2"][0]["ours"]["last"]["val_unseen"]["source"] == "eval/rl_global_last_val_unseen.metrics.json"
    check_md_matches_files(run, res, open(os.path.join(run, "results.md")).read())
    os.remove(os.path.join(run, "eval", "rl_success_last_val_seen.metrics.json"))
    assert run_report(run, "--strict", data_dir=synth_dir) == 2


def test_preset_and_features_come_from_the_checkpoints(tmp_path, synth_dir):
    run = make_run(tmp_path / "anyname")
    for name in ("rpa/best.pt", "rpa/last.pt"):
        save_ckpt(os.path.join(run, name), "rpa", 4, features="none", seed=3)
    assert run_report(run, data_dir=synth_dir) == 0
    res = read(os.path.join(run, "results.json"))
    assert res["preset"] == "smoke" and res["features"] == "none" and res["seeds"] == [0, 3]
    save_ckpt(os.path.join(run, "rpa/best.pt"), "rpa", 4, hidden=7)
    assert run_report(run, data_dir=synth_dir) == 0
    assert read(os.path.join(run, "results.json"))["preset"].startswith("custom")


def test_a_record_reports_as_its_run_and_is_refused_where_it_would_overwrite(tmp_path, synth_dir, capsys):
    """report.py --record: a new folder with the run's metrics, logs and done.json files and record.json, no
    checkpoint or trajectory; the report read from it equals the run's in every number (only the episode plot,
    which needs trajectories, is not drawn). Refused, nothing written: an existing folder, a folder inside the
    run, two runs, a malformed record.json. Planted bugs caught: read_run ignoring record.json (preset unknown);
    the diagnostics stored under other keys; the logs not copied (no environment model row)."""
    run = make_run(tmp_path / "smoke-geometry-s0")
    write(os.path.join(run, "eval", "rpa_last_val_unseen.results.json"),
          [{"instr_id": i, "trajectory": [[v, 0.0, 0.0] for v in t]} for i, t in TRAJ.items()])
    with open(os.path.join(run, "machines.txt"), "w") as f:
        f.write("2026-01-01T00:00:00Z Some CPU, AVX2, 2 cores, OMP_NUM_THREADS=1\n2026-01-02T00:00:00Z Other\n")
    assert run_report(run, "--strict", data_dir=synth_dir) == 0
    md = open(os.path.join(run, "results.md")).read()
    assert "**Machine** (machines.txt): seed 0: Some CPU, AVX2, 2 cores, OMP_NUM_THREADS=1, then Other" in md
    rec = str(tmp_path / "kept" / "smoke-geometry-s0")
    assert report.main([run, "--record", rec]) == 0
    kept = sorted(os.path.relpath(os.path.join(d, f), rec) for d, _, fs in os.walk(rec) for f in fs)
    assert {"record.json", "machines.txt", "envmodel/log.jsonl", "eval/rpa_last_val_unseen.metrics.json"} <= set(kept)
    assert not [f for f in kept if f.endswith((".pt", ".results.json", ".png", ".md"))], kept
    assert run_report(rec, "--strict", data_dir=synth_dir) == 0
    ours, theirs = read(os.path.join(run, "results.json")), read(os.path.join(rec, "results.json"))
    assert ours["preset"] == "smoke" and ours["envmodel"]["per_seed"][0]["iteration"] == 4
    assert ours["diagnostics"]["rpa"]["val_unseen"]["summary"]["length_mean"]["n"] == 1
    assert theirs["plots"]["episode.png"] != "ok" and theirs["plots"]["val_sr.png"] == "ok"
    for key in ("command", "plots", "episode"):  # run_dirs: "." in both
        ours.pop(key), theirs.pop(key)
    assert theirs == ours
    capsys.readouterr()
    for argv in ([run, "--record", rec], [run, "--record", os.path.join(run, "rec")],
                 [run, rec, "--record", str(tmp_path / "new")]):
        before = sorted(os.walk(tmp_path))
        try:
            code = report.main(argv)
        except SystemExit as exit:  # argparse's usage error
            code = exit.code
        assert code == 2 and capsys.readouterr().err.startswith("error:")
        assert sorted(os.walk(tmp_path)) == before
    write(os.path.join(rec, "record.json"), {"checkpoints": {}})
    assert run_report(rec, data_dir=synth_dir) == 2 and "record.json" in capsys.readouterr().err


def test_help(capsys):
    with pytest.raises(SystemExit) as exit:
        report.main(["--help"])
    out = capsys.readouterr().out
    assert exit.value.code == 0 and "--strict" in out and "results.md" in out
    with pytest.raises(SystemExit) as exit:
        report.main(["--wall", "x"])
    assert exit.value.code == 2 and capsys.readouterr().err.startswith("error:")


# ----------------------------------------------------------------------------------------------------------
# The whole pipeline (slow): one `PRESET=smoke bash train.sh` on a few scans of the real data (conftest.real_few:
# every graph, the tasks of six small scans), shared by every test below. Its rl stage is SIGKILLed once, after its
# checkpoint of iteration 2 of 4, which stops train.sh; the same command again resumes that stage and finishes. The
# tests read the finished run folder; the last one adds ABLATION=1's stages to it (an ablation on a finished seed, as
# train.sh allows), so it runs after the others.

WRAPPER = '''#!{python}
"""PYTHON for train.sh: runs everything with {python}; logs each `rpa.py train`; SIGKILLs the stage
{kill!r} once, right after its checkpoint of iteration 2 is written."""
import os, signal, sys
args = sys.argv[1:]
if args[:2] == ["rpa.py", "train"]:
    with open({log!r}, "a") as f:
        f.write(" ".join(args) + "\\n")
    out = args[args.index("--out") + 1]
    if os.path.basename(out) == {kill!r} and not os.path.exists({mark!r}):
        open({mark!r}, "w").close()
        sys.path.insert(0, os.getcwd())
        sys.argv = args
        import rpa
        from support import runs
        save = runs.save_checkpoint
        def save_then_die(path, **ckpt):
            save(path, **ckpt)
            if path.endswith("last.pt") and ckpt["iteration"] >= 2:
                os.kill(os.getpid(), signal.SIGKILL)
        runs.save_checkpoint = save_then_die
        sys.exit(rpa.main(args[1:]))
os.execv({python!r}, [{python!r}] + args)
'''


def train_sh(runs, data, python=sys.executable, check=True, **settings):
    env = dict(os.environ, RUNS=runs, PRESET="smoke", R2R_DATA=data, PYTHON=python, **settings)
    if "ABLATION" not in settings:
        env.pop("ABLATION", None)
    env.pop("SEED", None)
    env.pop("SEEDS", None)
    t0 = time.time()
    out = subprocess.run(["bash", os.path.join(ROOT, "train.sh")], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=1800)
    assert not check or out.returncode == 0, out.stderr[-3000:]
    return out, time.time() - t0


@pytest.fixture(scope="module")
def pipeline(real_few, tmp_path_factory):
    """PRESET=smoke bash train.sh on a few scans of the real data, its rl stage killed by SIGKILL after iteration 2
    of 4 (the first run), then the same command again, which must resume that stage and finish (out, the second)."""
    try:  # train.sh's check of its Python, this one: import numpy, scipy, torch, pytest, hypothesis, matplotlib
        for name in ("numpy", "scipy", "torch", "pytest", "hypothesis", "matplotlib"):
            __import__(name)
    except ImportError:
        pytest.skip("this Python lacks a package train.sh needs; it would set up a .venv")
    tmp = tmp_path_factory.mktemp("train_sh")
    runs, log, mark = str(tmp / "runs"), str(tmp / "train_calls.txt"), str(tmp / "killed")
    wrapper = tmp / "python"
    wrapper.write_text(WRAPPER.format(python=sys.executable, kill="rl", log=log, mark=mark))
    wrapper.chmod(wrapper.stat().st_mode | stat.S_IEXEC)
    first, first_seconds = train_sh(runs, real_few, python=str(wrapper), check=False)
    rl = os.path.join(runs, "smoke-geometry-s0", "rl")
    state = {"rc": first.returncode, "iteration": R.load_checkpoint(os.path.join(rl, "last.pt"), rpa.Config)["iteration"]
             if os.path.exists(os.path.join(rl, "last.pt")) else None, "done": os.path.exists(os.path.join(rl, "done.json"))}
    out, seconds = train_sh(runs, real_few, python=str(wrapper))
    return {"runs": runs, "run": os.path.join(runs, "smoke-geometry-s0"), "data": real_few, "out": out,
            "seconds": first_seconds + seconds, "first": first, "first_state": state, "wrapper": str(wrapper),
            "log": log, "calls": open(log).read().splitlines()}


def test_train_sh_report_has_every_cell_measured(pipeline):
    run = pipeline["run"]
    res = read(os.path.join(run, "results.json"))
    assert res["missing"] == [], res["missing"]
    assert res["table2"] is None and res["preset"] == "smoke" and res["features"] == "geometry"
    assert len(list(our_cells(res))) == (3 + 10 * 2) * 2  # 3 baselines, 10 runs x best/last
    assert set(res["wall"]["stages"]) == set(STAGES) and all(st["done"] for st in res["wall"]["stages"].values())
    assert res["wall"]["train_sh_seconds"] > 0
    assert report.main([run, "--strict"]) == 0


def test_train_sh_results_equal_the_metrics_files(pipeline):
    run = pipeline["run"]
    res = read(os.path.join(run, "results.json"))
    sources = set()
    for _, _, _, _, cell in our_cells(res):
        assert cell["metrics"] == read(os.path.join(run, cell["source"])), cell["source"]
        sources.add(cell["source"])
    evals = {"eval/" + p for p in os.listdir(os.path.join(run, "eval"))
             if p.endswith(".metrics.json") and not p.startswith("numpy_") and ".shuffled." not in p}
    assert evals == {s for s in sources if s.startswith("eval/")} and len(evals) == 10 * 2 * 2
    check_md_matches_files(run, res, open(os.path.join(run, "results.md")).read())


def test_train_sh_numpy_inference_equals_pytorch(pipeline):
    run = pipeline["run"]
    res = read(os.path.join(run, "results.json"))
    assert res["numpy_check"]["status"] == "equal", res["numpy_check"]
    for s in report.SPLITS:
        assert read(os.path.join(run, "eval", "numpy_rpa_best_%s.metrics.json" % s)).keys() == \
            read(os.path.join(run, "eval", "rpa_best_%s.metrics.json" % s)).keys()
    assert "NumPy metrics equal PyTorch" in open(os.path.join(run, "results.md")).read()
    for w in ("best", "last"):  # support/parity.py after each: no trajectory parts
        for s in report.SPLITS:
            parity = read(os.path.join(run, "eval", "numpy_rpa_%s_%s.parity.json" % (w, s)))
            n = len(read(os.path.join(run, "eval", "numpy_rpa_%s_%s.results.json" % (w, s))))
            assert (parity["differ"], parity["split"], parity["episodes"]) == ([], s, n) and n > 0


def test_train_sh_plots_are_pngs(pipeline):
    run = pipeline["run"]
    res = read(os.path.join(run, "results.json"))
    for name in ("envmodel_loss.png", "val_sr.png", "episode.png"):
        assert res["plots"][name] == "ok"
        assert_png(os.path.join(run, name))
    assert res["episode"]["instr_id"]


def test_train_sh_rerun_skips_every_stage(pipeline):
    run = pipeline["run"]
    ckpts = {p: os.path.getmtime(os.path.join(run, p)) for n in STAGES for p in (n + "/last.pt",)}
    metrics_files = {p: os.path.getmtime(os.path.join(run, "eval", p)) for p in os.listdir(os.path.join(run, "eval"))
                     if p.endswith(".metrics.json")}
    out, seconds = train_sh(pipeline["runs"], pipeline["data"])
    for name in STAGES:
        assert "%s: done, skipped" % name in out.stderr
    assert "training (" not in out.stderr
    assert ckpts == {p: os.path.getmtime(os.path.join(run, p)) for p in ckpts}
    assert metrics_files == {p: os.path.getmtime(os.path.join(run, "eval", p)) for p in metrics_files}
    assert seconds < min(120, pipeline["seconds"]), seconds
    assert read(os.path.join(run, "results.json"))["missing"] == []


@pytest.mark.slow
def test_train_sh_resumes_a_killed_stage(pipeline, tmp_path):
    """Planted bug caught: train.sh not passing --resume to a stage whose last.pt exists (the rerun then
    stops with 'exists; pass --resume'), or marking a killed stage done."""
    k = pipeline
    assert k["first"].returncode != 0 and k["first_state"] == {"rc": k["first"].returncode, "iteration": 2,
                                                               "done": False}, k["first"].stderr[-2000:]
    assert k["out"].returncode == 0, k["out"].stderr[-3000:]
    err = k["out"].stderr
    assert "xe_sample: done, skipped" in err and "rl: training" in err
    rl_calls = [c for c in k["calls"] if c.split("--out ")[1].split()[0].endswith("/rl")]
    assert len(rl_calls) == 2 and "--resume" not in rl_calls[0].split() and "--resume" in rl_calls[1].split()
    rl = os.path.join(k["run"], "rl")
    rows = [json.loads(x) for x in open(os.path.join(rl, "log.jsonl"))]
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4]
    # the resumed stage ends as the same stage run without a kill
    args = rl_calls[0].split()[1:]
    args[args.index("--out") + 1] = str(tmp_path / "rl_whole")
    threads = os.environ.get("OMP_NUM_THREADS", "1")  # train.sh's one seed trains in lanes, one thread each
    p = subprocess.run([sys.executable, "rpa.py"] + args, cwd=ROOT,
                       env=dict(os.environ, R2R_DATA=k["data"], OMP_NUM_THREADS=threads),
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    a = R.load_checkpoint(os.path.join(rl, "last.pt"), rpa.Config)
    b = R.load_checkpoint(str(tmp_path / "rl_whole" / "last.pt"), rpa.Config)
    assert a["iteration"] == b["iteration"] == 4 and a["model"].keys() == b["model"].keys()
    for key in a["model"]:
        assert torch.equal(a["model"][key], b["model"][key]), (key, float((a["model"][key] - b["model"][key]).abs().max()))
    assert open(os.path.join(rl, "log.jsonl")).read() == open(tmp_path / "rl_whole" / "log.jsonl").read()
    assert json.load(open(os.path.join(rl, "done.json")))["final"] == json.loads(p.stdout.splitlines()[-1])


@pytest.fixture(scope="module")
def ablation(pipeline):
    """ABLATION=1 PRESET=smoke bash train.sh on the pipeline's finished seed: Table 2's stages added to its run
    folder (the report then has Table 2, which the pipeline's tests above must not see: this runs last)."""
    out, _ = train_sh(pipeline["runs"], pipeline["data"], python=pipeline["wrapper"], check=False, ABLATION="1")
    return {"out": out, "run": pipeline["run"], "calls": open(pipeline["log"]).read().splitlines()}


@pytest.mark.slow
def test_train_sh_ablation_on_the_smoke_preset_adds_table_2(ablation):
    """ABLATION=1: the three other rewards from the same XE model, each evaluated; RPA with the paper's predictor is
    skipped with one line, the smoke preset's RPA having it already (a copy of rpa, not a row of its own); the
    report's Table 2 has every cell from a measurement file."""
    k = ablation
    assert k["out"].returncode == 0, k["out"].stderr[-3000:]
    run = k["run"]
    assert not os.path.exists(os.path.join(run, "rpa_plain")) and "ABLATION=predictor: skipped" in k["out"].stderr
    for name in ("rl_global", "rl_success", "rl_discounted"):
        assert os.path.exists(os.path.join(run, name, "done.json")), name
        for which in ("best", "last"):
            for split in ("val_seen", "val_unseen"):
                assert os.path.exists(os.path.join(run, "eval", "%s_%s_%s.metrics.json" % (name, which, split)))
    calls = {c.split("--out ")[1].split()[0].rsplit("/", 1)[1]: c for c in k["calls"]}
    for r in ("global", "success", "discounted"):
        assert "--reward %s " % r in calls["rl_" + r] and "xe_sample/last.pt" in calls["rl_" + r]
    res = json.load(open(os.path.join(run, "results.json")))
    assert res["missing"] == [], res["missing"]
    assert [r["row"] for r in res["table2"]] == ["Global Distance", "Success", "Discounted", "Discounted & Success"]
    for row in res["table2"]:
        for variant, splits in row["ours"].items():
            for split, cell in splits.items():
                assert cell["metrics"] == json.load(open(os.path.join(run, cell["source"]))), (row["row"], variant, split)
    assert "Table 2" in open(os.path.join(run, "results.md")).read()

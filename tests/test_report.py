"""report.py on hand-made run directories (a few tiny JSON files, no checkpoints, no R2R data): means and
standard deviations over seeds, the actions read from poses, the paper's cells, the refusals."""
import json
import math
import os

import pytest

import env_r2r as E
import report

T = math.radians(30)  # one turn or one camera step


def write(path, obj):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write(json.dumps(obj) if not isinstance(obj, list) or not obj or "iteration" not in obj[0]
                else "".join(json.dumps(r) + "\n" for r in obj))


def read(path):
    with open(path) as f:
        return json.load(f)


# start, left (heading 0 -> 330 degrees), right (back to 0), forward (another viewpoint), stop (the same pose)
LRFS = [["v0", 0.0, 0.0], ["v0", 11 * T, 0.0], ["v0", 0.0, 0.0], ["v1", 0.0, 0.0], ["v1", 0.0, 0.0]]
STOP = [["v0", 0.0, 0.0], ["v0", 0.0, 0.0]]


def make_seed(root, seed, sr, tl, episodes, shuffled_sr=None, envmodel=None, preset="cpu", features="geometry",
              rpa_seconds=None):
    """A run directory <preset>-<features>-s<seed> with the RPA last checkpoint's metrics and trajectories, and
    with rpa_seconds, a finished rpa stage of 50 iterations."""
    run = os.path.join(str(root), "%s-%s-s%d" % (preset, features, seed))
    if rpa_seconds is not None:
        write(os.path.join(run, "rpa", "done.json"), {"seconds": rpa_seconds})
        write(os.path.join(run, "rpa", "log.jsonl"), [{"iteration": i} for i in range(1, 51)])
    for split in report.SPLITS:
        m = dict(TL=tl, NE=5.0, SR=sr, OSR=0.4, SPL=0.2, nDTW=0.3, SDTW=0.1, CLS=0.3)
        if seed == 2:
            del m["OSR"]  # one seed without OSR: its cell says so
        write(os.path.join(run, "eval", "rpa_last_%s.metrics.json" % split), m)
        write(os.path.join(run, "eval", "rpa_last_%s.results.json" % split),
              [{"instr_id": "%d_0" % k, "trajectory": t} for k, t in enumerate(episodes)])
        if shuffled_sr is not None:
            write(os.path.join(run, "eval", "rpa_last_%s.shuffled.metrics.json" % split), dict(m, SR=shuffled_sr))
    if envmodel is not None:
        write(os.path.join(run, "envmodel", "log.jsonl"), envmodel)
    return run


def envmodel_log(model, per_action=True):
    """Two iterations, one validation; the two trivial predictors at 0.05 (mean) and 0.04 (copy)."""
    val = {"l_transition": model, "l_reward": 0.1, "mean_state": 0.05, "copy_state": 0.04}
    if per_action:
        val["per_action"] = {"forward": {"model": model, "mean_state": 0.05, "copy_state": 0.08, "n": 10},
                             "stop": {"model": 0.001, "mean_state": 0.05, "copy_state": 0.0, "n": 2}}
    return [{"iteration": 1, "l_transition": 0.1, "l_reward": 1.0},
            {"iteration": 2, "l_transition": 0.05, "l_reward": 0.5, "val": {s: val for s in report.SPLITS}}]


def md_row(md, model, label, after=""):
    """The cells of the first markdown row, after the text `after`, whose first two cells are model and label."""
    for line in (md.split(after, 1)[1] if after else md).splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and cells[:2] == [model, label]:
            return cells[2:]
    raise AssertionError("no row %s | %s" % (model, label))


def column(name, split="val_unseen"):
    return report.SPLITS.index(split) * len(report.COLUMNS) + report.COLUMNS.index(name)


# ----------------------------------------------------------------------------------------------------------


def test_derive_actions_by_hand():
    assert report.derive_actions(LRFS) == ["left", "right", "forward", "stop"]
    assert report.derive_actions(STOP) == ["stop"]
    # right from 330 degrees wraps to 0; up, then up again at the top (no change: not the last pose, so no-op)
    poses = [["v0", 11 * T, 0.0], ["v0", 0.0, 0.0], ["v0", 0.0, T], ["v0", 0.0, T], ["v0", 0.0, 0.0], ["v0", 0.0, 0.0]]
    assert report.derive_actions(poses) == ["right", "up", "no-op", "down", "stop"]
    assert report.derive_actions([["v0", 0.0, 0.0]]) == []
    with pytest.raises(E.DataError, match="not one action"):
        report.derive_actions([["v0", 0.0, 0.0], ["v0", 2 * T, 0.0]])


def test_action_stats_by_hand():
    st = report.action_stats([report.derive_actions(LRFS), report.derive_actions(STOP)])
    v = st["values"]
    assert (st["episodes"], st["actions"], st["turns"]) == (2, 5, 2)
    assert v["share_left"] == v["share_right"] == v["share_forward"] == pytest.approx(0.2)
    assert v["share_stop"] == pytest.approx(0.4) and v["share_up"] == v["share_down"] == v["share_no-op"] == 0.0
    assert v["turn_undo_share"] == 0.5  # left (nothing before it), right after left (undoes it)
    assert v["stop_within_2"] == 0.5
    assert (v["length_mean"], v["length_median"]) == (2.5, 2.5)
    assert st["length_histogram"] == {"1": 1, "4": 1}
    assert report.action_stats([["right", "left", "right", "left", "stop"]])["values"]["turn_undo_share"] == 0.75
    assert report.action_stats([["right", "left", "left", "right", "stop"]])["values"]["turn_undo_share"] == 0.5


def test_the_star_of_val_sr_is_the_iteration_best_pt_holds(tmp_path, monkeypatch):
    """report.py does not pick the best iteration again: it marks the one rpa.train_policy saved in best.pt,
    here 3, though the log's highest val_unseen SR is at 2."""
    run = str(tmp_path / "run")
    write(os.path.join(run, "rl", "log.jsonl"), [{"iteration": i, "val": {s: {"SR": sr} for s in report.SPLITS}}
                                               for i, sr in ((1, 0.1), (2, 0.3), (3, 0.2), (4, 0.25))])
    ckpts = {n: {"best_iteration": None, "last_iteration": None} for n in report.POLICY_RUNS}
    ckpts["rl"]["best_iteration"] = 3
    figures = []
    monkeypatch.setattr(report, "save", lambda fig, path: figures.append(fig) or "ok")
    assert report.plot_val_sr([{"run_dir": run, "seed": 0, "checkpoints": ckpts}], "val_sr.png", None) == "ok"
    stars = [(list(line.get_xdata()), list(line.get_ydata())) for ax in figures[0].axes for line in ax.get_lines()
             if line.get_marker() == "*"]
    assert stars == [([3], [20.0]), ([3], [20.0])]  # val_seen and val_unseen, SR in percent


def test_paper_cells_are_the_papers():
    assert report.PAPER_TABLE1["RPA"]["val_unseen"]["SR"] == 24.6
    assert report.PAPER_TABLE1["Random"]["val_unseen"] == dict(TL=9.77, NE=9.23, SR=16.3, OSR=22.0)
    assert report.PAPER_TABLE1["Student-forcing"]["test"]["SR"] == 20.4
    assert "test" not in report.PAPER_TABLE1["Teacher-forcing"]  # printed "-"
    assert report.PAPER_TABLE2["Discounted & Success"]["val_seen"] == dict(NE=5.82, SR=41.9, OSR=53.5)
    assert report.PAPER_TABLE2["Global Distance"]["val_unseen"]["SR"] == 19.0


def test_three_seeds_mean_and_std(tmp_path, capsys):
    runs = [make_seed(tmp_path, 0, sr=0.30, tl=9.0, episodes=[LRFS, STOP], shuffled_sr=0.10,
                      envmodel=envmodel_log(0.02), rpa_seconds=100),
            make_seed(tmp_path, 1, sr=0.32, tl=10.0, episodes=[LRFS, LRFS], shuffled_sr=0.12,
                      envmodel=envmodel_log(0.03), rpa_seconds=110),
            make_seed(tmp_path, 2, sr=0.34, tl=11.0, episodes=[STOP, STOP], shuffled_sr=0.14,
                      envmodel=envmodel_log(0.04), rpa_seconds=120)]
    assert report.main(runs[::-1] + ["--commit", "abc1234"]) == 0  # any order: sorted by seed
    out = os.path.join(str(tmp_path), "cpu-geometry")  # the default --out: the common name without -sN
    res = read(os.path.join(out, "results.json"))
    md = open(os.path.join(out, "results.md")).read()
    assert res["seeds"] == [0, 1, 2] and res["preset"] == "cpu" and res["features"] == "geometry"
    assert "geometric features computed from the navigation" in md and "NOT the paper's ResNet-152" in md

    rpa = next(r for r in res["table1"] if r["row"] == "RPA")
    cell = rpa["ours"]["last"]["val_unseen"]
    assert cell["metrics"]["SR"] == pytest.approx(0.32) and cell["std"]["SR"] == pytest.approx(0.02)
    assert [p["metrics"]["SR"] for p in cell["per_seed"]] == [0.30, 0.32, 0.34]
    assert [p["seed"] for p in cell["per_seed"]] == [0, 1, 2]
    assert rpa["paper"]["val_unseen"]["SR"] == pytest.approx(0.246)
    row = md_row(md, "RPA", "ours, last")
    assert row[column("SR")] == "32.0 ± 2.0" and row[column("TL")] == "10.00 ± 1.00"
    assert row[column("OSR")] == "40.0 ± 0.0 (2 of 3 seeds)"
    assert md_row(md, "RPA", "ours, best")[column("SR")] == "not run"
    assert md_row(md, "RPA", "paper")[column("SR")] == "24.6" and md_row(md, "RPA", "paper")[column("NE")] == "7.65"
    assert md_row(md, "Model-free RL, continued", "paper") == ["–"] * 12
    assert md_row(md, "RPA", "seed 1, last")[column("SR")] == "32.0"
    assert md_row(md, "RPA", "seed 2, last")[column("OSR")] == "–"
    assert md_row(md, "RPA", "9.15")[:3] == ["7.53", "25.3", "32.5"]  # the paper's test columns, for reference
    assert "Table 1 | RPA | last | val_unseen | OSR | seed 2" in res["missing"]
    assert "Table 1 | RPA | last | val_unseen | SR | seed 0" not in res["missing"]

    d = res["diagnostics"]["rpa"]["val_unseen"]["summary"]
    assert d["stop_within_2"] == {"mean": 0.5, "std": 0.5, "n": 3}  # 1/2, 0/2, 2/2
    assert d["SR_shuffled"]["mean"] == pytest.approx(0.12) and d["SR_shuffled"]["std"] == pytest.approx(0.02)
    assert d["turn_undo_share"] == {"mean": 0.5, "std": 0.0, "n": 2}  # seed 2 makes no turn
    beh = md_row(md, "rpa", "val_unseen", after="Behaviour:")
    assert beh[-1] == "12.0 ± 2.0" and beh[-2] == "32.0 ± 2.0" and beh[5] == "50.0 ± 50.0"
    # shares of left, right, up, down, forward, stop, no-op: left 1/5, 2/8, 0/2; stop 2/5, 2/8, 2/2
    assert md_row(md, "rpa", "val_unseen") == ["15.0 ± 13.2", "15.0 ± 13.2", "0.0 ± 0.0", "0.0 ± 0.0",
                                               "15.0 ± 13.2", "55.0 ± 39.7", "0.0 ± 0.0"]
    assert md_row(md, "rl", "val_unseen", after="Behaviour:")[-1] == "not run"
    per = res["diagnostics"]["rpa"]["val_unseen"]["per_seed"]
    assert [p["values"]["stop_within_2"] for p in per] == [0.5, 0.0, 1.0]

    env = res["envmodel"]["summary"]
    assert env["overall"]["ratio"]["mean"] == pytest.approx(0.75)  # 0.02, 0.03, 0.04 over 0.04
    assert env["overall"]["ratio"]["std"] == pytest.approx(0.25)
    assert env["forward"]["ratio"]["mean"] == pytest.approx(0.6)  # 0.02, 0.03, 0.04 over 0.05
    assert env["stop"]["ratio"]["n"] == 0  # copying the state is exact when the agent stops
    assert md_row(md, "all", "0.0300 ± 0.0100")[2:4] == ["0.75 ± 0.25", "not met"]
    assert md_row(md, "stop", "0.0010 ± 0.0000")[2] == "– (a baseline is exact)"
    assert res["plots"]["envmodel_loss.png"] == "ok" and os.path.isfile(os.path.join(out, "envmodel_loss.png"))
    assert "\n| rpa | 50 | 110 s (0h01m) ± 10 s | 2.20 s |\n| training stages, sum | | 110 s (0h01m) | |\n" in md
    assert "\n| this train.sh invocation (--wall) | | not measured | |\n" in md
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["results"] == os.path.join(out, "results.md")


def test_one_run_writes_into_it_and_reads_an_old_envmodel_log(tmp_path):
    run = make_seed(tmp_path, 0, sr=0.3, tl=9.0, episodes=[LRFS], rpa_seconds=45, envmodel=[
        {"iteration": 1, "l_transition": 0.1, "l_reward": 1.0, "val": {s: {"l_transition": 0.2, "l_reward": 1.0}
                                                                         for s in report.SPLITS}}])
    assert report.main([run, "--wall", "77"]) == 0
    res = read(os.path.join(run, "results.json"))
    md = open(os.path.join(run, "results.md")).read()
    assert res["seeds"] == [0] and res["run_dirs"] == [os.path.abspath(run)]
    rpa = res["table1"][-1]
    cell = rpa["ours"]["last"]["val_unseen"]
    assert cell["metrics"] == read(os.path.join(run, cell["source"])) and cell["std"]["SR"] is None
    assert md_row(md, "RPA", "ours, last")[column("SR")] == "30.0"  # one seed: no ± and no per-seed table
    assert "## Per seed" not in md and md_row(md, "rpa", "val_unseen", after="Behaviour:")[-1] == "not run"
    assert md_row(md, "all", "0.2000")[:3] == ["–", "–", "–"] and "older rpa.py" in md
    assert "issue" not in md.lower() and "could not be read" not in md
    assert ("| stage | iterations | wall | per iteration |\n|---|---:|---:|---:|\n"
            "| envmodel (not finished) | 1 | not measured | – |\n"
            "| rpa | 50 | 45 s | 0.90 s |\n| training stages, sum | | 45 s | |\n") in md
    assert "\n| this train.sh invocation (--wall) | | 77 s (0h01m) | |\n" in md


def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys):
    """A malformed file in a run directory stops the report with one line that names it, and writes nothing."""
    cases = []
    run = make_seed(tmp_path / "a", 0, 0.3, 9.0, [LRFS, [["v0", 0.0, 0.0], ["v0", 2 * T, 0.0]]])  # not one action
    cases.append((run, os.path.join(run, "eval", "rpa_last_val_seen.results.json"), "not one action"))
    run = make_seed(tmp_path / "b", 0, 0.3, 9.0, [STOP], envmodel=envmodel_log(0.02))
    with open(os.path.join(run, "envmodel", "log.jsonl"), "r+") as f:
        rows = f.read()
        f.seek(0)
        f.write('{"iteration": 0, "l_tr\n' + rows)  # a line cut short before the last: not a killed run's
    cases.append((run, os.path.join(run, "envmodel", "log.jsonl") + ", line 1, is not JSON", ""))
    run = make_seed(tmp_path / "c", 0, 0.3, 9.0, [STOP])
    with open(os.path.join(run, "eval", "rpa_last_val_unseen.metrics.json"), "w") as f:
        f.write("{")
    cases.append((run, os.path.join(run, "eval", "rpa_last_val_unseen.metrics.json"), "not valid JSON"))
    for run, where, what in cases:
        capsys.readouterr()
        assert report.main([run]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1 and where in err and what in err, err
        assert not os.path.exists(os.path.join(run, "results.md"))


def test_mixed_presets_features_or_a_repeated_seed_are_refused(tmp_path, capsys):
    a = make_seed(tmp_path / "a", 0, 0.3, 9.0, [STOP])
    for other, what in ((make_seed(tmp_path / "b", 1, 0.3, 9.0, [STOP], preset="smoke"), "preset"),
                        (make_seed(tmp_path / "c", 1, 0.3, 9.0, [STOP], features="none"), "features"),
                        (make_seed(tmp_path / "d", 0, 0.3, 9.0, [STOP]), "seed 0 repeats")):
        capsys.readouterr()
        assert report.main([a, other, "--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1 and what in err, err
    assert not os.path.exists(tmp_path / "out")
    assert report.main([a, str(tmp_path / "d")]) == 2  # not <name>-s<seed> and no --out
    assert "--out" in capsys.readouterr().err

"""report.py on hand-made run directories (a few tiny JSON files, no checkpoints, no R2R data): means and
standard deviations over seeds, the actions read from poses, the paper's cells, the last-K measure, "Is it the
look-ahead?" (paired t over seeds, the one-sided bounds of TOST), the progress look-ahead's rows and block, the oracles
of support/imagine.py and the gate, the NumPy check of the best and last checkpoints, and the refusals of bad input by
the real CLI: exit 2, one line, no file written or changed."""
import contextlib
import hashlib
import io
import json
import math
import os
import re
import subprocess

import pytest

import conftest
import env_r2r as E
from support import report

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
              rpa_seconds=None, controls=None):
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
    for name, sr_spl in (controls or {}).items():  # {run: (SR, SPL)} of its last checkpoint, both splits
        os.makedirs(os.path.join(run, name), exist_ok=True)
        for split in report.SPLITS:
            write(os.path.join(run, "eval", "%s_last_%s.metrics.json" % (name, split)),
                  dict(TL=9.0, NE=5.0, SR=sr_spl[0], OSR=0.4, SPL=sr_spl[1], nDTW=0.3))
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


def test_the_star_of_val_sr_is_the_iteration_best_pt_holds(tmp_path):
    """report.py does not pick the best iteration again: it marks the one rpa.train_policy saved in best.pt,
    here 3, though the log's highest val_unseen SR is at 2. RL starts from XE's last checkpoint, so it is drawn
    from where XE ends (its last logged iteration, 10), rl_cont from where RL ends; the random agent is a line."""
    run = str(tmp_path / "run")
    write(os.path.join(run, "xe_sample", "log.jsonl"), [{"iteration": i} for i in range(1, 11)])
    write(os.path.join(run, "rl", "log.jsonl"), [{"iteration": i, "val": {s: {"SR": sr} for s in report.SPLITS}}
                                               for i, sr in ((1, 0.1), (2, 0.3), (3, 0.2), (4, 0.25))])
    write(os.path.join(run, "rl_cont", "log.jsonl"), [{"iteration": 2, "val": {s: {"SR": 0.4} for s in report.SPLITS}}])
    ckpts = {n: {"best_iteration": None, "last_iteration": None} for n in report.POLICY_RUNS}
    ckpts["rl"]["best_iteration"] = 3
    fig = report.plot_val_sr([{"run_dir": run, "seed": 0, "checkpoints": ckpts}], None,
                             {"val_seen": 0.15, "val_unseen": None})
    stars = [(list(line.get_xdata()), list(line.get_ydata())) for ax in fig.axes for line in ax.get_lines()
             if line.get_marker() == "*"]
    assert stars == [([13], [20.0]), ([13], [20.0])]  # val_seen and val_unseen, SR in percent
    cont = [list(line.get_xdata()) for ax in fig.axes for line in ax.get_lines() if line.get_label() == "rl_cont"]
    assert cont == [[16], [16]]  # each split: 10 of XE, 4 of RL, then its own iteration 2
    assert [list(line.get_ydata()) for ax in fig.axes for line in ax.get_lines() if line.get_gid() == "random"] == [
        [15.0, 15.0]]  # val_seen's only: val_unseen has no random SR


def test_paper_cells_are_the_papers():
    assert report.PAPER_TABLE1["RPA"]["val_unseen"]["SR"] == 24.6
    assert report.PAPER_TABLE1["Random"]["val_unseen"] == dict(TL=9.77, NE=9.23, SR=16.3, OSR=22.0)
    assert report.PAPER_TABLE1["Student-forcing"]["val_seen"]["SR"] == 38.6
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
    assert "\n| rpa | 50 | 110 s |\n" in md and "\ntrain.sh: not measured.\n" in md  # the mean over the seeds
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["results"] == os.path.join(out, "results.md")


def test_one_run_writes_into_it_and_reads_an_old_envmodel_log(tmp_path):
    run = make_seed(tmp_path, 0, sr=0.3, tl=9.0, episodes=[LRFS], rpa_seconds=45, envmodel=[
        {"iteration": 1, "l_transition": 0.1, "l_reward": 1.0, "val": {s: {"l_transition": 0.2, "l_reward": 1.0}
                                                                         for s in report.SPLITS}}])
    assert report.main([run, "--wall", "77"]) == 0
    res = read(os.path.join(run, "results.json"))
    md = open(os.path.join(run, "results.md")).read()
    assert res["seeds"] == [0] and res["run_dirs"] == ["."] and "out_dir" not in res
    rpa = res["table1"][-1]
    cell = rpa["ours"]["last"]["val_unseen"]
    assert cell["metrics"] == read(os.path.join(run, cell["source"])) and cell["std"]["SR"] is None
    assert md_row(md, "RPA", "ours, last")[column("SR")] == "30.0"  # one seed: no ± and no per-seed table
    assert "## Per seed" not in md and md_row(md, "rpa", "val_unseen", after="Behaviour:")[-1] == "not run"
    assert md_row(md, "all", "0.2000")[:3] == ["–", "–", "–"]  # a log without the trivial predictors' MSE
    assert "issue" not in md.lower() and "could not be read" not in md
    assert ("| stage | iterations | wall |\n|---|---:|---:|\n"
            "| envmodel (not finished) | 1 | not measured |\n| rpa | 50 | 45 s |\n") in md
    assert "\ntrain.sh: 77 s.\n" in md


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
    cases.append((run, os.path.join(run, "envmodel", "log.jsonl") + ", line 1, is not a row of the log", ""))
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


# ----------------------------------------------------------------------------------------------------------
# "Is it the look-ahead?": RPA minus each control, paired by seed, Student's t over the seeds


def test_paired_t_by_hand():
    st = report.paired_t([1.0, 2.0, 3.0])  # mean 2, sd 1, t_{0.975, 2} = 4.303: 2 ± 4.303 / sqrt(3)
    assert (st["n"], st["mean"], st["sd"]) == (3, 2.0, 1.0) and st["t"] == pytest.approx(4.302653, abs=1e-6)
    assert st["ci"] == pytest.approx([-0.484138, 4.484138], abs=1e-6) and st["verdict"] == "no difference shown"
    assert st["test"] == "paired t, 3 seeds, two-sided 95 %"
    assert report.paired_t([5.0, 6.0, 7.0])["verdict"] == "RPA ahead"  # 6 ± 2.48: above 0
    assert report.paired_t([-5.0, -6.0, -7.0])["verdict"] == "RPA behind"
    assert report.paired_t([3.0, 3.0])["ci"] == [3.0, 3.0] and report.paired_t([0.0, 0.0])["verdict"] == \
        "no difference shown"  # an interval [0, 0] is not above 0
    one = report.paired_t([4.0])
    assert one["mean"] == 4.0 and one["ci"] is None and "needs at least two seeds" in one["verdict"]
    assert one["verdict"].startswith("no difference shown") and one["test"] == "paired t, 1 seed, two-sided 95 %"
    assert report.paired_t([])["verdict"] == "not run" and report.paired_t([])["mean"] is None


def test_one_sided_upper_bound_and_tost_margin_by_hand():
    """U = mean + t_{0.95, n-1} sd / sqrt(n), L = mean - t_{0.95, n-1} sd / sqrt(n), the TOST margin max(U, -L).
    Planted bugs caught: t_{0.975} in place of t_{0.95} (U 4.484 = the two-sided interval's end); the margin U alone
    (the second case's 3.686 becomes -0.314)."""
    # [1, 2, 3]: mean 2, sd 1, sd / sqrt(3) = 0.577350; t_{0.95, 2} = 2.919986 (a t table: 2.920);
    # 2.919986 * 0.577350 = 1.685854: U = 3.685854, L = 0.314146, margin max(3.685854, -0.314146) = 3.685854
    st = report.paired_t([1.0, 2.0, 3.0])
    assert st["t_one_sided"] == pytest.approx(2.919986, abs=1e-6)
    assert (st["U"], st["L"], st["tost_margin"]) == pytest.approx((3.685854, 0.314146, 3.685854), abs=1e-6)
    # [-1, -2, -3]: the mirror image, U = -0.314146, L = -3.685854: the margin is -L, 3.685854
    st = report.paired_t([-1.0, -2.0, -3.0])
    assert (st["U"], st["L"], st["tost_margin"]) == pytest.approx((-0.314146, -3.685854, 3.685854), abs=1e-6)
    # [0, 2]: mean 1, sd sqrt(2), sd / sqrt(2) = 1; t_{0.95, 1} = 6.313752: U = 7.313752, L = -5.313752, margin U
    st = report.paired_t([0.0, 2.0])
    assert (st["U"], st["L"], st["tost_margin"]) == pytest.approx((7.313752, -5.313752, 7.313752), abs=1e-6)
    # geometry's RPA minus RL continued, val_unseen SR, seeds 0-4 as results.md rounds them: mean -1.79 / 5 = -0.358;
    # squares of the deviations 1.208, -0.112, 0.698, -0.702, -1.092 sum to 3.64428, sd sqrt(3.64428 / 4) = 0.954500,
    # sd / sqrt(5) = 0.426865, t_{0.95, 4} = 2.131847, times it 0.910011: U = 0.552011, L = -1.268011, margin -L
    st = report.paired_t([0.85, -0.47, 0.34, -1.06, -1.45])
    assert st["sd"] == pytest.approx(0.954500, abs=1e-6)
    assert (st["U"], st["L"], st["tost_margin"]) == pytest.approx((0.552011, -1.268011, 1.268011), abs=1e-6)
    one = report.paired_t([4.0])  # one seed: no sd, no bound
    assert (one["U"], one["L"], one["tost_margin"]) == (None, None, None)


def val_log(dense, every=50, iters=1000, val_every=250):
    """A policy stage's log.jsonl: iterations 1 to iters, validated every val_every at val_unseen SR 0.10 and, with
    dense (SRs, the last one's at iters), at iters - j * every too (the dense end); val_seen SR 0.5 throughout."""
    srs = dict(zip(range(iters, 0, -every), dense[::-1]))
    return [dict({"iteration": i}, **({"val": {"val_seen": {"SR": 0.5}, "val_unseen": {"SR": srs.get(i, 0.10)}}}
                                      if i % val_every == 0 or i in srs else {})) for i in range(1, iters + 1)]


def test_last_k_sr_by_hand():
    """The mean SR of a stage's last LAST_K validations, where they are its dense end; else n/a, and why. Planted bugs
    caught: K off by one (sr[-LAST_K + 1:]: the mean 0.353 of the last three); the dense-end check removed (the old
    log's 250-apart validations averaged: 0.10, not n/a)."""
    assert report.LAST_K == 4
    # the cpu preset: every 250, and at 850, 900, 950, 1000 (0.30, 0.34, 0.32, 0.40); 750's 0.10 is not in it:
    # (0.30 + 0.34 + 0.32 + 0.40) / 4 = 1.36 / 4 = 0.34
    got = report.last_k_sr(val_log([0.30, 0.34, 0.32, 0.40]), "val_unseen")
    assert got["SR"] == pytest.approx(0.34) and got["iterations"] == [850, 900, 950, 1000] and got["why"] is None
    assert report.last_k_sr(val_log([0.30, 0.34, 0.32, 0.40]), "val_seen")["SR"] == pytest.approx(0.5)
    # validated every 100, and at 850 and 950 too: 800, 850, 900, 950, 1000, the last four 50 apart
    got = report.last_k_sr(val_log([0.2, 0.3, 0.4, 0.5, 0.6], val_every=100), "val_unseen")
    assert got["SR"] == pytest.approx((0.3 + 0.4 + 0.5 + 0.6) / 4) and got["iterations"] == [850, 900, 950, 1000]
    # an old log, validations 250 apart (250, 500, 750, 1000): evenly spaced, but as far apart as all the others
    old = report.last_k_sr(val_log([]), "val_unseen")
    assert old == {"SR": None, "iterations": [250, 500, 750, 1000], "why": "n/a (validated every 250 iterations)"}
    # a stage that validates only at its dense end (val_every past iters): from iteration 0, 850 is the larger gap
    assert report.last_k_sr(val_log([0.3, 0.3, 0.3, 0.3], val_every=2000), "val_unseen")["SR"] == pytest.approx(0.3)
    # three dense validations and 750's: 750, 900, 950, 1000 are not evenly spaced
    assert report.last_k_sr(val_log([0.3, 0.3, 0.3]), "val_unseen")["why"] == (
        "n/a (its last 4 validations, at iterations 750, 900, 950, 1000, are not evenly spaced)")
    assert report.last_k_sr(val_log([0.3, 0.3, 0.3, 0.3])[:990], "val_unseen")["why"] == (
        "n/a (no validation at its last iteration, 990)")  # a killed stage: its final window never came
    assert report.last_k_sr(val_log([], iters=750), "val_unseen")["why"] == "n/a (3 validations)"
    assert report.last_k_sr([], "val_unseen")["why"] == "not run"


def lookahead_seeds(root, n=3):
    """n seeds: RPA's last SR 0.30, 0.32, 0.34 (SPL 0.2); RL continued 1, 2, 3 points below in SR (same SPL);
    tau' = 0 5, 6, 7 points below in SR, 5 above in SPL; the untrained environment model on seeds 0 and 1 only."""
    return [make_seed(root, k, sr=0.30 + 0.02 * k, tl=9.0, episodes=[STOP], controls=dict(
        rl_cont=(0.29 + 0.01 * k, 0.2), rpa_zeros=(0.25 + 0.01 * k, 0.25),
        **({"rpa_untrained": (0.30, 0.1)} if k < 2 else {}))) for k in range(n)]


def test_lookahead_over_three_seeds(tmp_path):
    runs = lookahead_seeds(tmp_path)
    assert report.main(runs + ["--commit", "abc1234"]) == 0
    out = os.path.join(str(tmp_path), "cpu-geometry")
    res, md = read(os.path.join(out, "results.json")), open(os.path.join(out, "results.md")).read()
    la = res["comparisons"]["lookahead"]["controls"]
    cont = la["rl_cont"]["val_unseen SR"]
    assert cont["differences"] == pytest.approx([1.0, 2.0, 3.0]) and cont["mean"] == pytest.approx(2.0)
    assert cont["sd"] == pytest.approx(1.0) and cont["ci"] == pytest.approx([-0.484138, 4.484138], abs=1e-6)
    assert cont["verdict"] == "no difference shown" and [p["seed"] for p in cont["pairs"]] == [0, 1, 2]
    assert la["rl_cont"]["sources"]["val_unseen"] == ["eval/rpa_last_val_unseen.metrics.json",
                                                      "eval/rl_cont_last_val_unseen.metrics.json"]
    assert la["rl_cont"]["val_seen SPL"]["ci"] == pytest.approx([0.0, 0.0], abs=1e-9)
    assert la["rpa_zeros"]["val_unseen SR"]["mean"] == pytest.approx(6.0)
    assert la["rpa_zeros"]["val_unseen SR"]["verdict"] == "RPA ahead"
    assert la["rpa_zeros"]["val_seen SPL"]["verdict"] == "RPA behind"  # 5 points below on every seed
    unt = la["rpa_untrained"]["val_unseen SR"]
    assert unt["n"] == 2 and unt["differences"] == pytest.approx([0.0, 2.0]) and unt["test"].startswith("paired t, 2 seeds")
    assert unt["ci"] == pytest.approx([1 - 12.706205, 1 + 12.706205], abs=1e-5)  # t_{0.975, 1} = 12.706, sd sqrt(2)
    assert (cont["U"], cont["tost_margin"]) == pytest.approx((3.685854, 3.685854), abs=1e-6)  # as by hand above
    section = md.split("## Is it the look-ahead?", 1)[1].split("\n## ", 1)[0]
    assert "**Headline: the last checkpoint**: the mean of the last 4 validations is not there for every seed (seed " \
        "0's rpa, val_unseen: not run, and " in section  # no stage has a log
    assert md_row(section, "Model-free RL, continued", "val_unseen") == [
        "SR", "last checkpoint (headline)", "seed 0 +1.00, seed 1 +2.00, seed 2 +3.00", "+2.00", "1.00",
        "[-0.48, 4.48]", "+3.69", "3.69", "paired t, 3 seeds, two-sided 95 %", "no difference shown"]
    assert "| U, one-sided 95 % upper bound (TOST) | TOST equivalence margin |" in section
    assert md_row(section, "RPA, imagination removed (tau' = 0)", "val_unseen")[-6:] == [
        "1.00", "[3.52, 8.48]", "+7.69", "7.69", "paired t, 3 seeds, two-sided 95 %", "RPA ahead"]
    assert md_row(md, "RPA, imagination removed (tau' = 0)", "ours, last")[column("SR")] == "26.0 ± 1.0"
    assert md_row(md, "RPA, untrained environment model", "ours, last")[column("SR")] == "30.0 ± 0.0 (2 of 3 seeds)"
    assert "Table 1 | RPA, untrained environment model | last | val_unseen | SR | seed 2" in res["missing"]


def rows_of(section, *first):
    """The cells of every markdown row of section whose first cells are first."""
    rows = [[c.strip() for c in line.strip().strip("|").split("|")] for line in section.splitlines()
            if line.startswith("|")]
    return [r for r in rows if r[:len(first)] == list(first)]


def test_the_last_k_mean_is_the_headline_where_every_seed_has_it(tmp_path):
    """Three seeds whose RPA and controls validate densely at their ends (val_log): each model by both measures, the
    paired differences by each, and the last 4 validations the headline; then seed 2's RPA log an old one (every
    250 iterations): the last checkpoint is the headline, the report says why, and the last-K pairs are seeds 0, 1.
    Planted bug caught: the headline the last 4 validations whatever the seeds have (the second half fails)."""
    runs = lookahead_seeds(tmp_path)
    for k, run in enumerate(runs):
        # RPA's last four val_unseen SR, (0.38 + 0.42 + 0.40 + 0.40) / 4 = 0.40 on every seed; RL continued's
        # 0.38, 0.36, 0.34: 2, 4, 6 points; tau' = 0's and the untrained model's 0.40 (seeds 0 and 1): 0 points
        write(os.path.join(run, "rpa", "log.jsonl"), val_log([0.38, 0.42, 0.40, 0.40]))
        write(os.path.join(run, "rl_cont", "log.jsonl"), val_log([0.38 - 0.02 * k] * 4))
        for name in ("rpa_zeros", "rpa_untrained")[:1 + (k < 2)]:
            write(os.path.join(run, name, "log.jsonl"), val_log([0.40] * 4))
    assert report.main(runs + ["--commit", "abc1234"]) == 0
    out = os.path.join(str(tmp_path), "cpu-geometry")
    res, md = read(os.path.join(out, "results.json")), open(os.path.join(out, "results.md")).read()
    la = res["comparisons"]["lookahead"]
    assert la["headline"] == {"measure": "last 4 validations", "lacking": []}
    cont = la["controls"]["rl_cont"]["val_unseen SR, last 4 validations"]
    # [2, 4, 6]: mean 4, sd 2, sd / sqrt(3) = 1.154701; t_{0.975, 2} = 4.302653: 4 ± 4.968276;
    # t_{0.95, 2} = 2.919986: U = 4 + 3.371709 = 7.371709, L = 0.628291, margin 7.371709
    assert cont["differences"] == pytest.approx([2.0, 4.0, 6.0]) and cont["sd"] == pytest.approx(2.0)
    assert cont["ci"] == pytest.approx([-0.968276, 8.968276], abs=1e-6)
    assert (cont["U"], cont["L"], cont["tost_margin"]) == pytest.approx((7.371709, 0.628291, 7.371709), abs=1e-6)
    assert la["controls"]["rl_cont"]["val_unseen SR"]["differences"] == pytest.approx([1.0, 2.0, 3.0])  # as before
    assert la["controls"]["rpa_untrained"]["val_unseen SR, last 4 validations"]["n"] == 2
    section = md.split("## Is it the look-ahead?", 1)[1].split("\n## ", 1)[0]
    assert "**Headline: the last 4 validations** (every seed's RPA and controls have them)." in section
    assert rows_of(section, "Model-free RL, continued", "val_unseen", "SR", "last 4 validations (headline)") == [[
        "Model-free RL, continued", "val_unseen", "SR", "last 4 validations (headline)",
        "seed 0 +2.00, seed 1 +4.00, seed 2 +6.00", "+4.00", "2.00", "[-0.97, 8.97]", "+7.37", "7.37",
        "paired t, 3 seeds, two-sided 95 %", "no difference shown"]]
    assert rows_of(section, "Model-free RL, continued", "val_unseen", "SR", "last checkpoint")[0][4:6] == [
        "seed 0 +1.00, seed 1 +2.00, seed 2 +3.00", "+2.00"]
    measures = md.split("## Two measures", 1)[1].split("\n## ", 1)[0]
    assert "| model | seen SR, last checkpoint | seen SR, last 4 validations | unseen SR, last checkpoint | unseen " \
        "SR, last 4 validations | the last 4 validations' iterations |" in measures
    assert rows_of(measures, "RPA") == [["RPA", "32.0 ± 2.0", "50.0 ± 0.0", "32.0 ± 2.0", "40.0 ± 0.0",
                                         "850, 900, 950, 1000"]]  # val_seen SR 0.5 at every validation
    assert rows_of(measures, "Model-free RL, continued")[0][3:5] == ["30.0 ± 1.0", "36.0 ± 2.0"]

    write(os.path.join(runs[2], "rpa", "log.jsonl"), val_log([]))  # seed 2's RPA: validated every 250 iterations
    assert report.main(runs + ["--commit", "abc1234"]) == 0
    res, md = read(os.path.join(out, "results.json")), open(os.path.join(out, "results.md")).read()
    la = res["comparisons"]["lookahead"]
    assert la["headline"]["measure"] == "last checkpoint" and la["headline"]["lacking"] == [
        "seed 2's rpa, val_unseen: n/a (validated every 250 iterations)",
        "seed 2's rpa, val_seen: n/a (validated every 250 iterations)"]
    cont = la["controls"]["rl_cont"]["val_unseen SR, last 4 validations"]
    assert [p["seed"] for p in cont["pairs"]] == [0, 1] and cont["differences"] == pytest.approx([2.0, 4.0])
    assert cont["why_missing"] == ["n/a (validated every 250 iterations)"] and not cont["headline"]
    section = md.split("## Is it the look-ahead?", 1)[1].split("\n## ", 1)[0]
    assert "**Headline: the last checkpoint**: the mean of the last 4 validations is not there for every seed (seed " \
        "2's rpa, val_unseen: n/a (validated every 250 iterations), and 1 more)." in section
    assert rows_of(section, "Model-free RL, continued", "val_unseen", "SR", "last checkpoint (headline)")
    measures = md.split("## Two measures", 1)[1].split("\n## ", 1)[0]
    assert rows_of(measures, "RPA")[0][4] == "40.0 ± 0.0 (2 of 3 seeds)"


def test_lookahead_with_one_seed_needs_two(tmp_path):
    run = lookahead_seeds(tmp_path, n=1)[0]
    assert report.main([run]) == 0
    md = open(os.path.join(run, "results.md")).read()
    section = md.split("## Is it the look-ahead?", 1)[1].split("\n## ", 1)[0]
    assert md_row(section, "Model-free RL, continued", "val_unseen") == [
        "SR", "last checkpoint (headline)", "seed 0 +1.00", "+1.00", "–", "–", "–", "–",
        "paired t, 1 seed, two-sided 95 %", "no difference shown (the interval needs at least two seeds)"]


def test_lookahead_without_controls_is_not_run(tmp_path):
    run = make_seed(tmp_path, 0, sr=0.3, tl=9.0, episodes=[STOP])
    assert report.main([run]) == 0
    md = open(os.path.join(run, "results.md")).read()
    assert md_row(md, "Model-free RL, continued", "val_seen")[-1] == "not run"
    assert "RPA, imagination removed" not in md.split("## Is it the look-ahead?")[0]  # no row without its folder


def test_the_study_plot_draws_each_seeds_cell(tmp_path):
    """study.png, over several seeds: each model row's dots are its seeds' val_unseen SR of the last checkpoints
    (the cells of results.json), its mean and t interval, the paper's value, the random agent's mean; a row with
    fewer seeds says which; one run gets no study plot. Planted bugs caught: the best checkpoints' SR plotted
    instead of the last (only RPA's row, at 50 %); the random line drawn from val_seen (19 instead of 17)."""
    runs = lookahead_seeds(tmp_path)
    for k, run in enumerate(runs):
        write(os.path.join(run, "eval", "rpa_best_val_unseen.metrics.json"), dict(TL=9.0, NE=5.0, SR=0.5))
        write(os.path.join(run, "eval", "rpa_last_val_seen.metrics.json"), dict(TL=9.0, NE=5.0, SR=0.9))
        for split, sr in (("val_unseen", 0.16 + 0.01 * k), ("val_seen", 0.19)):
            write(os.path.join(run, "baseline_random_%s.json" % split), dict(TL=9.0, NE=9.0, SR=sr))
        if k < 2:  # Table 2's Global Distance reward on seeds 0 and 1
            os.makedirs(os.path.join(run, "rl_global"), exist_ok=True)
            write(os.path.join(run, "eval", "rl_global_last_val_unseen.metrics.json"), dict(SR=0.33 + 0.02 * k))
    assert report.main(runs + ["--commit", "abc1234"]) == 0
    out = os.path.join(str(tmp_path), "cpu-geometry")
    res, md = read(os.path.join(out, "results.json")), open(os.path.join(out, "results.md")).read()
    assert res["plots"]["study.png"] == "ok" and "![The study: " in md and "](study.png)" in md
    with open(os.path.join(out, "study.png"), "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image
    assert matplotlib.image.imread(os.path.join(out, "study.png")).shape[:2] >= (150, 600)

    fig = report.plot_study(res)  # from results.json, as main drew it
    drawn = {line.get_gid(): list(line.get_xdata()) for line in fig.axes[0].get_lines() if line.get_gid()}
    ticks = [t.get_text() for t in fig.axes[0].get_yticklabels()]
    assert ticks == ["Model-free RL, continued", "RPA", "RPA, imagination removed (tau' = 0)",
                     "RPA, untrained environment model (seeds 0, 1)",
                     "Model-free RL, Global Distance reward (seeds 0, 1)"]
    assert drawn["seeds rpa"] == pytest.approx([30.0, 32.0, 34.0]) and drawn["mean rpa"] == pytest.approx([32.0])
    assert drawn["interval rpa"] == pytest.approx([32 - 4.302653 * 2 / math.sqrt(3), 32 + 4.302653 * 2 / math.sqrt(3)])
    assert drawn["paper rpa"] == pytest.approx([24.6]) and "paper rl_cont" not in drawn
    assert drawn["seeds rpa_untrained"] == pytest.approx([30.0, 30.0])
    assert drawn["seeds rl_global"] == pytest.approx([33.0, 35.0]) and drawn["paper rl_global"] == pytest.approx([19.0])
    assert drawn["random"] == pytest.approx([17.0, 17.0])  # the mean of 16, 17, 18: a vertical line
    for row in res["table1"] + res["table2"]:  # every dot is a seed's cell, and every cell with an SR is a dot
        cells = [100 * p["metrics"]["SR"] for p in row["ours"].get("last", {}).get("val_unseen", {}).get(
            "per_seed", []) if p["metrics"] and "SR" in p["metrics"]]
        if row["name"] in report.POLICY_RUNS and row["row"] != "Discounted & Success":
            assert drawn.get("seeds " + row["name"], []) == pytest.approx(cells), row["row"]
    title = fig.axes[0].get_title()
    assert title.startswith("cpu preset, seeds 0, 1, 2") and "geometric features" in title and \
        "NOT the paper's ResNet-152" in title
    assert fig.axes[0].get_xlabel().endswith("last checkpoints, on every instruction")  # no log has a dense end

    one = runs[0]
    assert report.main([one]) == 0
    assert "study.png" not in read(os.path.join(one, "results.json"))["plots"]
    assert not os.path.exists(os.path.join(one, "study.png"))


def test_the_study_plot_draws_the_last_k_mean_where_every_row_has_it(tmp_path):
    """study.png draws the study's measure, each seed's mean of its last 4 validations, where every row has it for
    each of its seeds, and says so; where one seed's stage lacks it (an old log), every row's last checkpoint.
    Planted bug caught: the last checkpoint drawn whatever the logs have (the first half fails)."""
    runs = lookahead_seeds(tmp_path)
    for k, run in enumerate(runs):  # the last four val_unseen SR: RPA's 0.40 on every seed, RL continued's 0.36 + k
        write(os.path.join(run, "rpa", "log.jsonl"), val_log([0.38, 0.42, 0.40, 0.40]))
        write(os.path.join(run, "rl_cont", "log.jsonl"), val_log([0.36 + 0.01 * k] * 4))
        for name in ("rpa_zeros", "rpa_untrained")[:1 + (k < 2)]:
            write(os.path.join(run, name, "log.jsonl"), val_log([0.35] * 4))
    assert report.main(runs + ["--commit", "abc1234"]) == 0
    res = read(os.path.join(str(tmp_path), "cpu-geometry", "results.json"))
    fig = report.plot_study(res)
    drawn = {line.get_gid(): list(line.get_xdata()) for line in fig.axes[0].get_lines() if line.get_gid()}
    assert drawn["seeds rpa"] == pytest.approx([40.0, 40.0, 40.0]) and drawn["mean rpa"] == pytest.approx([40.0])
    assert drawn["seeds rl_cont"] == pytest.approx([36.0, 37.0, 38.0])
    assert drawn["seeds rpa_untrained"] == pytest.approx([35.0, 35.0])  # its two seeds
    assert "the mean of the last 4 validations" in fig.axes[0].get_xlabel()

    write(os.path.join(runs[2], "rpa_zeros", "log.jsonl"), val_log([]))  # seed 2's tau' = 0: every 250 iterations
    assert report.main(runs + ["--commit", "abc1234"]) == 0
    fig = report.plot_study(read(os.path.join(str(tmp_path), "cpu-geometry", "results.json")))
    drawn = {line.get_gid(): list(line.get_xdata()) for line in fig.axes[0].get_lines() if line.get_gid()}
    assert drawn["seeds rpa"] == pytest.approx([30.0, 32.0, 34.0])  # the last checkpoints, as lookahead_seeds
    assert fig.axes[0].get_xlabel().endswith("last checkpoints, on every instruction")


def test_the_differences_plot_draws_each_comparisons_paired_differences(tmp_path):
    """differences.png, over several seeds: one row per model and control of the comparisons, in their order; its
    dots the seeds' paired val_unseen SR differences (points) by the block's headline measure, their mean, 95 %
    interval and U (one-sided 95 %), and the lines at 0 and at +-2 points. Planted bugs caught: the val_seen SR drawn
    (the dense part: RPA minus RL continued 0 there, val_seen's last 4 being 0.5 for both); U drawn at the interval's
    upper end (4.48, not 3.69); the last checkpoint drawn whatever the block's headline (the dense part: 1, 2, 3)."""
    runs = progress_seeds(tmp_path)
    assert report.main(runs + ["--commit", "abc1234"]) == 0
    out = os.path.join(str(tmp_path), "cpu-geometry")
    res, md = read(os.path.join(out, "results.json")), open(os.path.join(out, "results.md")).read()
    assert res["plots"]["differences.png"] == "ok" and "](differences.png)" in md
    import matplotlib.image
    assert matplotlib.image.imread(os.path.join(out, "differences.png")).shape[:2] >= (300, 600)
    fig = report.plot_differences(res)
    ax = fig.axes[0]
    drawn = {line.get_gid(): list(line.get_xdata()) for line in ax.get_lines() if line.get_gid()}
    rows = ["rpa-rl_cont", "rpa-rpa_zeros", "rpa-rpa_untrained", "rpa_progress-rpa_progress_zeros",
            "rpa_progress-rl_cont_progress", "rpa_progress-rpa"]
    assert [t.get_text().split("\n")[0] for t in ax.get_yticklabels()] == ["RPA minus"] * 3 + [
        "RPA, progress look-ahead (beyond the paper) minus"] * 3
    assert [g[len("seeds "):] for g in drawn if g.startswith("seeds ")] == rows
    expected = {"rpa-rl_cont": [1, 2, 3], "rpa-rpa_zeros": [5, 6, 7], "rpa-rpa_untrained": [0, 2],
                "rpa_progress-rpa_progress_zeros": [0, 1, -1], "rpa_progress-rl_cont_progress": [4, 5, 6],
                "rpa_progress-rpa": [3, 4, 2]}
    for gid, d in expected.items():
        assert drawn["seeds " + gid] == pytest.approx(d, abs=1e-9), gid
        assert drawn["mean " + gid] == pytest.approx([sum(d) / len(d)], abs=1e-9), gid
    assert drawn["interval rpa-rl_cont"] == pytest.approx([-0.484138, 4.484138], abs=1e-6)
    assert drawn["U rpa-rl_cont"] == pytest.approx([2 + 2.919986 / math.sqrt(3)], abs=1e-6)  # t_{0.95, 2} sd / sqrt 3
    assert drawn["U rpa-rpa_untrained"] == pytest.approx([1 + 6.313752 * math.sqrt(2) / math.sqrt(2)], abs=1e-5)
    assert drawn["zero"] == [0, 0] and drawn["smallest effect"] == [2.0, 2.0]  # the last of -2 and +2
    assert ax.get_xlabel().endswith("(points): last checkpoint")  # no log has a dense end

    for k, run in enumerate(runs):  # the last four val_unseen SR: RPA 0.40, its controls 0.37; val_seen 0.5 for all
        write(os.path.join(run, "rpa", "log.jsonl"), val_log([0.40] * 4))
        for name in ("rl_cont", "rpa_zeros", "rpa_untrained")[:2 + (k < 2)]:  # the untrained model: seeds 0 and 1
            write(os.path.join(run, name, "log.jsonl"), val_log([0.37] * 4))
    assert report.main(runs + ["--commit", "abc1234"]) == 0
    fig = report.plot_differences(read(os.path.join(out, "results.json")))
    drawn = {line.get_gid(): list(line.get_xdata()) for line in fig.axes[0].get_lines() if line.get_gid()}
    assert drawn["seeds rpa-rl_cont"] == pytest.approx([3, 3, 3]) and drawn["seeds rpa-rpa_untrained"] == \
        pytest.approx([3, 3])  # the lookahead block's headline: the last 4 validations
    assert drawn["seeds rpa_progress-rpa"] == pytest.approx([3, 4, 2])  # its block's: the last checkpoint
    assert fig.axes[0].get_xlabel().endswith("(points): last 4 validations or last checkpoint")

    one = runs[0]
    assert report.main([one]) == 0
    assert "differences.png" not in read(os.path.join(one, "results.json"))["plots"]


# ----------------------------------------------------------------------------------------------------------
# Beyond the paper: the progress look-ahead and its controls, the oracles of support/imagine.py and the gate


def progress_seeds(root):
    """lookahead_seeds with the progress look-ahead (last SR 0.33, 0.36, 0.36, SPL 0.25: 3, 4, 2 points above RPA,
    5 in SPL) and its two controls: tau' = 0 at 0.33, 0.35, 0.37 (0, +1, -1 points below it), RL continued with the
    progress loss at 0.29, 0.31, 0.30 (4, 5, 6 below it)."""
    runs = lookahead_seeds(root)
    for k, run in enumerate(runs):
        make_seed(root, k, sr=0.30 + 0.02 * k, tl=9.0, episodes=[STOP], controls={
            "rpa_progress": ((0.33, 0.36, 0.36)[k], 0.25), "rpa_progress_zeros": ((0.33, 0.35, 0.37)[k], 0.25),
            "rl_cont_progress": ((0.29, 0.31, 0.30)[k], 0.25)})
    return runs


def test_the_progress_look_ahead_is_three_rows_and_a_comparison_block_by_hand(tmp_path):
    """The three runs beyond the paper are rows of Table 1, of the two measures and of study.png; "Does the progress
    look-ahead help?" is the variant minus each of its two controls and minus RPA, paired by seed, as "Is it the
    look-ahead?" computes it; a run without them has none of their rows and says the block is not run. Planted bugs
    caught: comparison() reading RPA's cells as every block's model (the variant minus RPA: 0, 0, 0); the differences
    control minus model (-3, -4, -2); PROGRESS_RUNS left out of OPTIONAL_RUNS (the block made, and its rows "not
    run", in the run without them)."""
    runs = progress_seeds(tmp_path)
    assert report.main(runs + ["--commit", "abc1234"]) == 0
    out = os.path.join(str(tmp_path), "cpu-geometry")
    res, md = read(os.path.join(out, "results.json")), open(os.path.join(out, "results.md")).read()
    # 0.33, 0.36, 0.36: mean 0.35, sd sqrt((0.02^2 + 0.01^2 + 0.01^2) / 2) = 0.0173
    assert md_row(md, "RPA, progress look-ahead (beyond the paper)", "ours, last")[column("SR")] == "35.0 ± 1.7"
    assert md_row(md, "RPA, progress look-ahead, tau' = 0 (the progress head an auxiliary loss alone)",
                  "ours, last")[column("SR")] == "35.0 ± 2.0"
    assert md_row(md, "Model-free RL, continued, with the progress loss", "ours, last")[column("SPL")] == "25.0 ± 0.0"
    measures = md.split("## Two measures", 1)[1].split("\n## ", 1)[0]
    assert rows_of(measures, "RPA, progress look-ahead (beyond the paper)")[0][3] == "35.0 ± 1.7"

    block = res["comparisons"]["progress"]
    assert (block["model"], list(block["controls"])) == ("rpa_progress", ["rpa_progress_zeros", "rl_cont_progress",
                                                                          "rpa"])
    assert list(res["comparisons"]["lookahead"]["controls"]) == list(report.CONTROLS)  # RPA's block as before
    # minus RPA: [3, 4, 2], mean 3, sd 1, sd / sqrt(3) = 0.577350; t_{0.975, 2} = 4.302653: 3 ± 2.484138;
    # t_{0.95, 2} = 2.919986: U = 3 + 1.685854 = 4.685854, L = 1.314146, margin U
    rpa = block["controls"]["rpa"]["val_unseen SR"]
    assert rpa["differences"] == pytest.approx([3.0, 4.0, 2.0]) and [p["seed"] for p in rpa["pairs"]] == [0, 1, 2]
    assert (rpa["mean"], rpa["sd"]) == pytest.approx((3.0, 1.0))
    assert rpa["ci"] == pytest.approx([0.515862, 5.484138], abs=1e-6) and rpa["verdict"] == "the variant ahead"
    assert (rpa["U"], rpa["L"], rpa["tost_margin"]) == pytest.approx((4.685854, 1.314146, 4.685854), abs=1e-6)
    # minus tau' = 0: 0.33 - 0.33, 0.36 - 0.35, 0.36 - 0.37: [0, 1, -1], mean 0, sd 1: U 1.685854,
    # L -1.685854, margin 1.685854; minus RL continued with the loss: [4, 5, 6], mean 5: 5 ± 2.484138
    zeros = block["controls"]["rpa_progress_zeros"]["val_unseen SR"]
    assert zeros["differences"] == pytest.approx([0.0, 1.0, -1.0], abs=1e-9) and zeros["verdict"] == \
        "no difference shown"
    assert (zeros["U"], zeros["L"], zeros["tost_margin"]) == pytest.approx((1.685854, -1.685854, 1.685854), abs=1e-6)
    cont = block["controls"]["rl_cont_progress"]["val_unseen SR"]
    assert cont["differences"] == pytest.approx([4.0, 5.0, 6.0]) and cont["ci"] == pytest.approx(
        [2.515862, 7.484138], abs=1e-6)
    assert block["controls"]["rpa"]["val_seen SPL"]["differences"] == pytest.approx([5.0, 5.0, 5.0])
    section = md.split("## Does the progress look-ahead help?", 1)[1].split("\n## ", 1)[0]
    assert "| the variant minus | split |" in section
    assert rows_of(section, "RPA", "val_unseen", "SR", "last checkpoint (headline)") == [[
        "RPA", "val_unseen", "SR", "last checkpoint (headline)", "seed 0 +3.00, seed 1 +4.00, seed 2 +2.00", "+3.00",
        "1.00", "[0.52, 5.48]", "+4.69", "4.69", "paired t, 3 seeds, two-sided 95 %", "the variant ahead"]]
    assert rows_of(section, "Model-free RL, continued, with the progress loss", "val_unseen", "SR")[0][5:8] == [
        "+5.00", "1.00", "[2.52, 7.48]"]

    fig = report.plot_study(res)
    ticks = [t.get_text() for t in fig.axes[0].get_yticklabels()]
    assert ticks[-3:] == ["RPA, progress look-ahead (beyond the paper)",
                          "RPA, progress look-ahead, tau' = 0 (the progress head an auxiliary loss alone)",
                          "Model-free RL, continued, with the progress loss"]
    drawn = {line.get_gid(): list(line.get_xdata()) for line in fig.axes[0].get_lines() if line.get_gid()}
    assert drawn["seeds rpa_progress"] == pytest.approx([33.0, 36.0, 36.0])

    plain = lookahead_seeds(tmp_path / "plain")[0]  # no progress stage: none of its rows, its block not run
    assert report.main([plain]) == 0
    res, md = read(os.path.join(plain, "results.json")), open(os.path.join(plain, "results.md")).read()
    assert "progress" not in res["comparisons"] and not [line for line in md.split("## Does the progress", 1)[0]
                                                         .splitlines() if "progress" in line and "|" in line]
    assert "## Does the progress look-ahead help?\n\nnot run (no rpa_progress stage).\n" in md


LABELS = {"goal_distance": "reads the goal (a test's label)", "true_states": "goal-free (a test's label)",
          "other_goal": "negative control (a test's label)"}


def imagination_json(learned, oracles, r, n=40):
    """imagination.json as support/imagine.py writes it, with the fields the report reads: learned (SR, SPL, NE),
    {oracle: (SR, SPL, NE)} labelled as LABELS, and r the reward correlation where forward is available."""
    metrics = lambda m: dict(zip(("SR", "SPL", "NE"), m), TL=9.0, OSR=0.5)  # noqa: E731
    return {"checkpoint": "x/last.pt", "split": "val_unseen", "episodes": 100, "per_depth": [],
            "learned": metrics(learned), "oracles": {o: dict(metrics(m), label=LABELS[o]) for o, m in oracles.items()},
            "forward_first_step": {"forward available": {"n": n, "reward_pearson": r, "r_true_mean": 0.1},
                                   "forward not available": {"n": 3, "reward_pearson": None}}}


def test_the_oracles_minus_the_learned_look_ahead_and_the_gate_by_hand(tmp_path):
    """Each oracle's SR, SPL and NE beside the learned look-ahead's, labelled as imagination.json labels them; each
    oracle minus the learned one, paired by seed; the gate, the forward reward correlation of the variant against
    GATE = 0.5, per seed and on the mean, RPA's beside it; a record copies imagination.json and table.md, not the
    picture. Planted bugs caught: the gate passing above GATE only (seed 1's r of exactly 0.5 fails); the
    differences learned minus oracle (-5, -4, -6); NE scaled to points like SR (-50 for -0.5); KEPT without
    imagine_*/ (the record reports the oracles not run)."""
    runs = lookahead_seeds(tmp_path)
    for k, run in enumerate(runs):
        sr = 0.30 + 0.02 * k  # the learned look-ahead's SR; goal_distance's 0.35, 0.36, 0.40: 5, 4, 6 points above
        write(os.path.join(run, "imagine_rpa", "imagination.json"), imagination_json((sr, 0.25, 6.0), {
            "goal_distance": ((0.35, 0.36, 0.40)[k], 0.30, (5.5, 5.0, 5.0)[k]), "true_states": (sr, 0.25, 6.0),
            "other_goal": (0.20, 0.15, 8.0)}, (0.05, 0.02, None)[k]))
        write(os.path.join(run, "imagine_rpa_progress", "imagination.json"), imagination_json((0.40, 0.3, 5.0), {
            "goal_distance": (0.45, 0.35, 4.5)}, (0.6, 0.5, 0.55)[k]))
    assert report.main(runs + ["--commit", "abc1234"]) == 0
    out = os.path.join(str(tmp_path), "cpu-geometry")
    res, md = read(os.path.join(out, "results.json")), open(os.path.join(out, "results.md")).read()
    o = res["oracles"]["rpa"]
    assert o["labels"] == LABELS and o["source"] == "imagine_rpa/imagination.json"
    goal = o["minus_learned"]["goal_distance"]
    # SR: [5, 4, 6], mean 5, sd 1: 5 ± 2.484138, above 0
    assert goal["SR"]["differences"] == pytest.approx([5.0, 4.0, 6.0]) and goal["SR"]["ci"] == pytest.approx(
        [2.515862, 7.484138], abs=1e-6) and goal["SR"]["verdict"] == "the oracle higher"
    # NE, metres: [-0.5, -1, -1], mean -0.833333, sd 0.288675, sd / sqrt(3) = 0.166667; 4.302653 * it = 0.717109
    assert goal["NE"]["differences"] == pytest.approx([-0.5, -1.0, -1.0])
    assert goal["NE"]["ci"] == pytest.approx([-1.550442, -0.116225], abs=1e-6) and goal["NE"]["verdict"] == \
        "the oracle lower"
    assert o["minus_learned"]["true_states"]["SR"]["differences"] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)
    assert o["minus_learned"]["other_goal"]["SR"]["mean"] == pytest.approx(-12.0)  # -10, -12, -14
    section = md.split("## The oracles of the look-ahead", 1)[1].split("\n## ", 1)[0]
    assert rows_of(section, "RPA", "learned look-ahead") == [["RPA", "learned look-ahead", "val_unseen 100",
                                                               "32.0 ± 2.0", "25.0 ± 0.0", "6.00 ± 0.00"]]
    assert rows_of(section, "RPA", "oracle goal_distance: reads the goal (a test's label)")[0][3:] == [
        "37.0 ± 2.6", "30.0 ± 0.0", "5.17 ± 0.29"]
    assert rows_of(section, "RPA", "goal_distance", "NE")[0][3:7] == [
        "seed 0 -0.50, seed 1 -1.00, seed 2 -1.00", "-0.83", "0.29", "[-1.55, -0.12]"]
    assert rows_of(section, "RPA, progress look-ahead (beyond the paper)", "goal_distance", "SR")[0][3] == \
        "seed 0 +5.00, seed 1 +5.00, seed 2 +5.00"

    assert res["gate"]["threshold"] == report.GATE == 0.5
    variant, paper = res["gate"]["models"]["rpa_progress"], res["gate"]["models"]["rpa"]
    assert [p["verdict"] for p in variant["per_seed"]] == ["pass", "pass", "pass"]  # 0.6, 0.5 (at the gate), 0.55
    assert variant["mean"] == pytest.approx(0.55) and variant["verdict"] == "pass"
    assert [p["verdict"] for p in paper["per_seed"]] == ["fail", "fail", "n/a (r undefined)"]
    assert paper["mean"] == pytest.approx(0.035) and paper["n"] == 2 and paper["verdict"] == "fail"
    assert rows_of(section, "RPA, progress look-ahead (beyond the paper)", "seed 0 0.600 (40 decisions), seed 1 "
                   "0.500 (40 decisions), seed 2 0.550 (40 decisions)") == [[
                       "RPA, progress look-ahead (beyond the paper)", "seed 0 0.600 (40 decisions), seed 1 0.500 "
                       "(40 decisions), seed 2 0.550 (40 decisions)", "0.550", "seed 0 pass, seed 1 pass, seed 2 "
                       "pass", "pass"]]
    assert rows_of(section, "RPA")[-1][2:] == ["0.035 (2 of 3 seeds)", "seed 0 fail, seed 1 fail, seed 2 n/a (r "
                                               "undefined)", "fail"]
    assert "GATE = 0.5" in section

    write(os.path.join(runs[2], "imagine_rpa_progress", "imagination.json"), imagination_json(
        (0.40, 0.3, 5.0), {"goal_distance": (0.45, 0.35, 4.5)}, 0.2))  # (0.6 + 0.5 + 0.2) / 3 = 0.433: below
    assert report.main(runs + ["--commit", "abc1234"]) == 0
    variant = read(os.path.join(out, "results.json"))["gate"]["models"]["rpa_progress"]
    assert variant["mean"] == pytest.approx(1.3 / 3) and variant["verdict"] == "fail"
    assert variant["per_seed"][2]["verdict"] == "fail"

    for name in ("table.md", "imagination.png"):
        write(os.path.join(runs[0], "imagine_rpa", name), "| depth |")
    rec = str(tmp_path / "records" / "cpu-geometry-s0")
    report.write_record(runs[0], rec)
    assert sorted(os.listdir(os.path.join(rec, "imagine_rpa"))) == ["imagination.json", "table.md"]
    assert report.main([rec]) == 0
    assert read(os.path.join(rec, "results.json"))["oracles"]["rpa"]["per_seed"] == o["per_seed"][:1]


def numpy_files(run, which, sr=0.3):
    """The PyTorch metrics and trajectories of RPA's best or last checkpoint, and infer_numpy.py's (SR sr)."""
    for split in report.SPLITS:
        m = dict(TL=9.0, NE=5.0, SR=0.3, OSR=0.4, SPL=0.2, nDTW=0.3)
        episodes = [{"instr_id": "0_0", "trajectory": STOP}]
        write(os.path.join(run, "eval", "rpa_%s_%s.metrics.json" % (which, split)), m)
        write(os.path.join(run, "eval", "rpa_%s_%s.results.json" % (which, split)), episodes)
        write(os.path.join(run, "eval", "numpy_rpa_%s_%s.metrics.json" % (which, split)), dict(m, SR=sr))
        write(os.path.join(run, "eval", "numpy_rpa_%s_%s.results.json" % (which, split)), episodes)


def test_the_numpy_check_reads_the_best_and_the_last_checkpoints(tmp_path, capsys):
    """The NumPy check is "equal" only where each checkpoint checked is: the last's differing fails the report (exit
    1) though the best's is equal; a checkpoint not checked says so; a record carries both, and one made before the
    last's check (record.json without numpy_check.last) reads as the best's status, its last not run. Planted bugs
    caught: numpy_check reading the best checkpoint's files for both (exit 0 where the last differs); the status the
    best's alone, or both_status the first's (exit 0 likewise); check_record without the old records' default (the
    old record refused, exit 2)."""
    run = make_seed(tmp_path, 0, sr=0.3, tl=9.0, episodes=[STOP])
    numpy_files(run, "best")
    numpy_files(run, "last")
    assert report.main([run]) == 0
    res, md = read(os.path.join(run, "results.json")), open(os.path.join(run, "results.md")).read()
    nc = res["numpy_check"]
    assert (nc["status"], nc["checkpoints"]) == ("equal", {"best": "equal", "last": "equal"})
    assert nc["per_seed"][0]["last"]["splits"]["val_unseen"]["trajectories"] == "identical (1 episodes)"
    assert "\n- best checkpoint: equal\n- last checkpoint: equal\n" in md and "NumPy metrics equal PyTorch" in md

    numpy_files(run, "last", sr=0.3 + 1e-6)  # the last's NumPy metrics differ, the best's do not
    capsys.readouterr()
    assert report.main([run]) == 1
    assert "FAIL" in capsys.readouterr().err
    nc = read(os.path.join(run, "results.json"))["numpy_check"]
    assert (nc["status"], nc["checkpoints"]) == ("differ", {"best": "equal", "last": "differ"})
    assert nc["per_seed"][0]["last"]["splits"]["val_seen"]["differ"] == {"SR": [0.3, 0.3 + 1e-6]}

    for split in report.SPLITS:  # the last not checked
        os.unlink(os.path.join(run, "eval", "numpy_rpa_last_%s.metrics.json" % split))
    assert report.main([run]) == 0
    res, md = read(os.path.join(run, "results.json")), open(os.path.join(run, "results.md")).read()
    assert (res["numpy_check"]["status"], res["numpy_check"]["checkpoints"]["last"]) == ("equal", "not run")
    assert "- last checkpoint: not run (no eval/numpy_rpa_last_*.metrics.json)" in md

    numpy_files(run, "last")
    rec = str(tmp_path / "record")
    report.write_record(run, rec)
    record = read(os.path.join(rec, "record.json"))
    assert record["numpy_check"]["status"] == "equal" and record["numpy_check"]["last"]["status"] == "equal"
    del record["numpy_check"]["last"]  # a record made before train.sh checked the last checkpoint
    write(os.path.join(rec, "record.json"), record)
    assert report.main([rec]) == 0
    res, md = read(os.path.join(rec, "results.json")), open(os.path.join(rec, "results.md")).read()
    assert (res["numpy_check"]["status"], res["numpy_check"]["checkpoints"]) == ("equal", {"best": "equal",
                                                                                          "last": "not run"})
    assert "- last checkpoint: not run (not in this record, made before train.sh checked the last checkpoint)" in md
    record["numpy_check"]["status"] = "differ"  # its best's status is the record's
    write(os.path.join(rec, "record.json"), record)
    assert report.main([rec]) == 1


def test_a_trajectory_that_parts_at_a_tie_is_equal_and_one_that_does_not_is_a_failure(tmp_path, capsys):
    """The NumPy check with support/parity.py's file: a trajectory that parts from PyTorch's where NumPy's logits of
    the two actions are within TIE_TOL is a tie (status equal, exit 0, the tie listed in results.md, its file kept in
    a record); a gap above it, none (no action gives PyTorch's pose), a file naming another episode, or no file:
    differ, exit 1. Planted bugs caught: ties_of not reading the gap (every parting a tie: exit 0 at a gap of 1e-4);
    not matching the episodes (exit 0 where the file names another); KEPT without parity files (the record's
    results.md lists no tie)."""
    run = make_seed(tmp_path, 0, sr=0.3, tl=9.0, episodes=[STOP])
    numpy_files(run, "best")
    numpy_files(run, "last")
    np_res = os.path.join(run, "eval", "numpy_rpa_last_val_seen.results.json")
    write(np_res, [{"instr_id": "0_0", "trajectory": LRFS}])  # the same metrics, another trajectory
    parity = os.path.join(run, "eval", "numpy_rpa_last_val_seen.parity.json")
    one = {"instr_id": "0_0", "step": 0, "numpy": "left", "pytorch": ["stop"], "logits": [1.0] * 6}
    for gap, iid, code in ((0.0, "0_0", 0), (report.TIE_TOL, "0_0", 0), (1e-4, "0_0", 1), (None, "0_0", 1),
                           (0.0, "1_0", 1)):
        write(parity, {"episodes": 1, "differ": [dict(one, gap=gap, instr_id=iid)], "split": "val_seen"})
        capsys.readouterr()
        assert report.main([run]) == code, (gap, iid)
        nc = read(os.path.join(run, "results.json"))["numpy_check"]
        traj = nc["per_seed"][0]["last"]["splits"]["val_seen"]["trajectories"]
        assert (nc["status"], traj) == (("equal", "identical but for 1 tie of 1 episodes") if code == 0 else
                                        ("differ", "differ")), (gap, iid)
        assert ("FAIL" in capsys.readouterr().err) == (code == 1)
    write(parity, {"episodes": 1, "differ": [dict(one, gap=0.0)], "split": "val_seen"})
    assert report.main([run]) == 0
    tie = ("- a tie (support/parity.py: where the trajectories part, NumPy's logit of its action minus that of "
           "PyTorch's is 0, within 1e-05): seed 0, last checkpoint, val_seen, episode 0_0, step 0, NumPy left, "
           "PyTorch stop")
    assert tie in open(os.path.join(run, "results.md")).read()
    rec = str(tmp_path / "record")
    report.write_record(run, rec)
    assert os.path.isfile(os.path.join(rec, "eval", "numpy_rpa_last_val_seen.parity.json"))
    assert report.main([rec]) == 0  # a record of no checkpoint: its seed unknown
    assert tie.replace("seed 0", "seed unknown") in open(os.path.join(rec, "results.md")).read()
    os.unlink(parity)  # no file: the trajectories differ
    assert report.main([run]) == 1
    write(parity, {"differ": [{"instr_id": 3}]})  # not parity.py's: one line, exit 2
    assert report.main([run]) == 2
    assert "numpy_rpa_last_val_seen.parity.json: the file is" in capsys.readouterr().err


# ----------------------------------------------------------------------------------------------------------
# Bad input: one line "error: ...", exit 2, and no file created or changed; through report.main in this process
# (what `python -m support.report` answers, without a process's imports), the torn log through the real CLI

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NUMBER = re.compile(r"\b(nan|inf|infinity)\b", re.I)


def hashes(root):
    """{path: sha256} of every file under root."""
    out = {}
    for d, _, files in os.walk(root):
        for name in files:
            with open(os.path.join(d, name), "rb") as f:
                out[os.path.join(d, name)] = hashlib.sha256(f.read()).hexdigest()
    return out


def cli(*args):
    p = subprocess.run(conftest.command("support.report", *args), capture_output=True,
                       text=True, cwd=ROOT)
    return p.returncode, p.stdout, p.stderr


def main_cli(*args):
    """report.main(argv) in this process, answering as cli does: (exit status, stdout, stderr)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            rc = report.main([str(a) for a in args])
        except SystemExit as e:  # argparse's usage errors
            rc = e.code
    return rc, out.getvalue(), err.getvalue()


def unwritable(tmp_path):
    """A folder this user cannot write in: a read-only one, or for root (who writes anywhere) /sys."""
    if os.geteuid() != 0:
        d = tmp_path / "read-only"
        d.mkdir(mode=0o555)
        return d / "out"
    if os.path.isdir("/sys") and not os.access("/sys", os.W_OK | os.X_OK) or os.path.isdir("/sys/kernel"):
        return "/sys/report-out"
    pytest.skip("no folder that root cannot write")


def put_in(d, keys, value):
    """d with d[k1][k2]... = value."""
    inner = d
    for k in keys[:-1]:
        inner = inner[k]
    inner[keys[-1]] = value
    return d


def plant(run, rel, text):
    path = os.path.join(run, rel)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write(text)
    return path


BAD = {  # case: (arguments after the run directory, what to plant in it or None, words the error must hold)
    "wall nan": (["--wall", "nan"], None, ["--wall", "nan"]),
    "wall inf": (["--wall", "inf"], None, ["--wall", "inf"]),
    "wall -5": (["--wall", "-5"], None, ["--wall", "-5", "at least 0"]),
    "out onto a file": (["--out", "{tmp}/a-file"], None, ["{tmp}/a-file", "is a file"]),
    "out unwritable": (["--out", "{unwritable}"], None, ["cannot write"]),
    "log of 100,000 [": ([], ("rpa/log.jsonl", "[" * 100000 + '\n{"iteration": 1}\n'), ["rpa/log.jsonl, line 1"]),
    "log line broken, not the last": ([], ("rl/log.jsonl", '{"iteration": 1, "l\n{"iteration": 2}\n'),
                                      ["rl/log.jsonl, line 1"]),
    "baseline SR high": ([], ("baseline_random_val_seen.json", '{"SR": "high", "NE": 5.0}'),
                         ["baseline_random_val_seen.json", 'SR is "high", not a finite number']),
    "metric NaN": ([], ("eval/rpa_last_val_unseen.metrics.json", '{"SR": NaN}'),
                   ["rpa_last_val_unseen.metrics.json", "SR is NaN"]),
    "metric Infinity": ([], ("eval/rl_best_val_seen.metrics.json", '{"TL": 9.0, "NE": Infinity}'),
                        ["rl_best_val_seen.metrics.json", "NE is Infinity"]),
    "metrics a list": ([], ("eval/rpa_best_val_seen.metrics.json", "[0.3]"),
                       ["rpa_best_val_seen.metrics.json", "not a metrics file"]),
    "metrics nested 100,000 deep": ([], ("baseline_stop_val_unseen.json", "[" * 100000),
                                    ["baseline_stop_val_unseen.json", "nested too deeply"]),
    "done.json a list": ([], ("rpa/done.json", "[1, 2]"), ["rpa/done.json", "not a stage's done.json"]),
    "done.json seconds NaN": ([], ("rl/done.json", '{"seconds": NaN}'), ["rl/done.json"]),
    "results not episodes": ([], ("eval/rpa_last_val_seen.results.json", '{"instr_id": 1}'),
                             ["rpa_last_val_seen.results.json", "not a results file"]),
    "results with an empty trajectory": ([], ("eval/rpa_last_val_unseen.results.json",
                                              '[{"instr_id": "21_0", "trajectory": []}]'),
                                         ["rpa_last_val_unseen.results.json", "not a results file"]),
    "imagination an oracle's SR a string": ([], ("imagine_rpa/imagination.json", json.dumps(put_in(imagination_json(
        (0.3, 0.2, 6.0), {"goal_distance": (0.4, 0.3, 5.0)}, 0.1), ("oracles", "goal_distance", "SR"), "high"))),
        ["imagine_rpa/imagination.json: oracles.goal_distance.SR is \"high\", not a finite number"]),
    "imagination r a string": ([], ("imagine_rpa_progress/imagination.json", json.dumps(imagination_json(
        (0.3, 0.2, 6.0), {}, "0.6"))), ['forward_first_step["forward available"].reward_pearson is "0.6"']),
    "imagination without a label": ([], ("imagine_rpa/imagination.json", json.dumps(put_in(imagination_json(
        (0.3, 0.2, 6.0), {"other_goal": (0.2, 0.1, 8.0)}, 0.1), ("oracles", "other_goal", "label"), None))),
        ["oracles.other_goal.label is null, not a string"]),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_refused_and_writes_nothing(tmp_path, case):
    args, planted, words = BAD[case]
    run = make_seed(tmp_path, 0, sr=0.3, tl=9.0, episodes=[LRFS], envmodel=envmodel_log(0.02), rpa_seconds=5)
    assert report.main([run, "--out", str(tmp_path / "first")]) == 0  # the same run is fine before the plant
    (tmp_path / "a-file").write_text("not a folder")
    if planted:
        plant(run, *planted)
    fill = {"tmp": str(tmp_path), "unwritable": unwritable(tmp_path) if "{unwritable}" in args else ""}
    before = hashes(tmp_path)
    rc, out, err = main_cli(run, *[a.format(**fill) for a in args])
    assert rc == 2 and err.startswith("error: ") and err.count("\n") == 1 and out == "", (rc, out, err)
    for w in words:
        assert w.format(**fill) in err, err
    assert hashes(tmp_path) == before  # no file created or changed, results.md and the plots included
    assert not os.path.exists(os.path.join(run, "results.md"))


def test_a_torn_only_line_is_dropped_and_no_table_holds_nan(tmp_path):
    """A log whose only line is cut short (100,000 "[": a run killed while writing it) is a run with no rows, not
    an error, and no table holds "nan"; a log row holding NaN (which rpa.py never writes: check_finite stops a run
    first) is refused with one line naming its file and line, as every value read from a file is bounded."""
    run = make_seed(tmp_path, 0, sr=0.3, tl=9.0, episodes=[LRFS], rpa_seconds=5, envmodel=envmodel_log(0.02))
    plant(run, "rl/log.jsonl", "[" * 100000)
    rc, out, err = cli(run, "--wall", "12.5")
    assert rc == 0 and "Traceback" not in err, err
    md = open(os.path.join(run, "results.md")).read()
    assert md_row(md, "stop", "0.0010")[2] == "– (a baseline is exact)"
    assert [line for line in md.splitlines() if line.startswith("|") and NUMBER.search(line)] == []
    assert "\ntrain.sh: 12 s.\n" in md
    with open(os.path.join(run, "results.json")) as f:  # strict JSON: no NaN or Infinity there either
        res = json.loads(f.read(), parse_constant=lambda c: pytest.fail("results.json holds %s" % c))
    assert res["envmodel"]["per_seed"][0]["overall"]["model"] == 0.02 and res["envmodel"]["per_seed"][0]["stop"]["model"] == 0.001
    assert "rl" not in res["wall"]["stages"]  # no row and no done.json: not run
    nan = make_seed(tmp_path / "nan", 0, sr=0.3, tl=9.0, episodes=[LRFS], envmodel=envmodel_log(float("nan")))
    rc, out, err = cli(nan, "--wall", "12.5")
    assert rc == 2 and err.strip().splitlines()[-1].startswith("error: ") and "envmodel/log.jsonl, line 2" in err, err

"""The results of train.sh, beside the paper's: results.md, results.json and plots, for one run directory
or for several seeds of one preset and feature source.

    python report.py runs/cpu-geometry-s0 --wall 3600        # one run: writes into the run directory
    python report.py runs/cpu-geometry-s0 --strict           # exit 2 when a cell of ours has no measurement
    python report.py runs/cpu-geometry-s0 runs/cpu-geometry-s1 runs/cpu-geometry-s2 [--out runs/cpu-geometry]

Several run directories must share the preset and the feature source and differ in the seed; they are
written into --out (default: their common name without -sN). Every cell of ours is then the mean +- the
sample standard deviation (ddof=1) over the seeds; results.json and the "Per seed" tables hold each seed's.

Reads only what the pipeline measured: baseline_<agent>_<split>.json, eval/<run>_<best|last>_<split>
.metrics.json, .results.json and .shuffled.metrics.json, <run>/done.json and log.jsonl,
eval/numpy_rpa_best_<split>.metrics.json, and the checkpoints' config and iteration. Writes:

    results.md          Table 1 (and Table 2 after ABLATION=1) laid out like the paper's, our rows beside
                        the paper's; diagnostics of the trained policies; the environment model against
                        two trivial predictors; feature source, preset, seeds, commit, machine, wall time
    results.json        the same numbers, each of our cells with the file it was read from
    envmodel_loss.png   the environment model's transition and reward losses (the paper's Figure 3)
    val_sr.png          validation SR over iterations of every policy phase
    episode.png         one val_unseen episode of the RPA model on its scan's graph (the paper's Figure 5)

A missing input makes its cell or plot "not run", never a crash. Exit status: 0; 1 when the NumPy
inference of the RPA model does not reproduce the PyTorch metrics; 2 with --strict when a cell of ours
is empty, or on bad input, said in one line (a malformed file, runs of different presets or features, a
repeated seed, a usage error).
"""
import argparse
import glob
import json
import os
import platform
import re
import shlex
import subprocess
import sys
import textwrap

import numpy as np

import env_r2r as E

SPLITS = ("val_seen", "val_unseen")
PAPER_SPLITS = SPLITS + ("test",)
COLUMNS = ("TL", "NE", "SR", "OSR", "SPL", "nDTW")  # the paper's four, then SPL and nDTW
PAPER_COLUMNS = ("TL", "NE", "SR", "OSR")
PERCENT = ("SR", "OSR", "SPL", "nDTW", "SDTW", "CLS")  # fractions in our files, percent in the tables
TRAINED_RUNS = ("xe_teacher", "xe_sample", "rl", "rl_cont", "rpa", "rpa_plain")
ABLATION_RUNS = ("rl_global", "rl_success", "rl_discounted")
POLICY_RUNS = TRAINED_RUNS + ABLATION_RUNS
STAGES = ("xe_teacher", "xe_sample", "rl", "rl_cont", "envmodel", "rpa", "rpa_plain") + ABLATION_RUNS
NUMPY_TOL = 1e-9
ENVMODEL_TARGET = 0.5  # the environment model's next-state MSE over the better trivial predictor's
ENVMODEL_COLUMNS = ("model", "mean_state", "copy_state", "ratio", "n")
RUN_NAME = re.compile(r"^(?P<preset>[^-]+)-(?P<features>.+)-s(?P<seed>\d+)$")  # train.sh: <preset>-<features>-s<seed>
# config fields that train.sh sets per run, so that runs of one preset may differ in them
RUN_FIELDS = {"features", "data_dir", "seed", "device", "feedback", "reward", "iters", "predictor_residual"}
STD_NOTE = "sample standard deviation over seeds (ddof=1); none with one seed"

# (label, kind, name, paper row): a baseline agent of env_r2r.py, a training run evaluated from its
# checkpoints, or a row that only the paper has. The paper's Teacher-forcing and Student-forcing rows are
# the models of Anderson et al. (CVPR 2018); our XE is trained with student forcing (--feedback sample).
TABLE1 = [("Shortest", "baseline", "shortest", "Shortest"), ("Random", "baseline", "random", "Random"),
          ("Stop", "baseline", "stop", None), ("Teacher-forcing", "run", "xe_teacher", "Teacher-forcing"),
          ("Student-forcing", "paper", None, "Student-forcing"), ("XE", "run", "xe_sample", "XE"),
          ("Model-free RL", "run", "rl", "Model-free RL"), ("Model-free RL, continued", "run", "rl_cont", None),
          ("RPA", "run", "rpa", "RPA"),
          ("RPA, the paper's stand-alone action predictor", "run", "rpa_plain", None)]  # ABLATION=predictor only
OPTIONAL_RUNS = ("rpa_plain",)  # rows shown only where a run directory has them
TABLE2 = [("Global Distance", "run", "rl_global", "Global Distance"), ("Success", "run", "rl_success", "Success"),
          ("Discounted", "run", "rl_discounted", "Discounted"),
          ("Discounted & Success", "run", "rl", "Discounted & Success")]

# The paper's numbers exactly as printed (TL and NE in metres, SR and OSR in percent), keyed by its row.
# Table 1 of Wang et al. (ECCV 2018); it prints "-" for Teacher-forcing on test (None, left out).
TABLE1_PRINTED = {  # row: (Val Seen, Val Unseen, Test), each (TL, NE, SR, OSR)
    "Shortest": ((10.19, 0.00, 100, 100), (9.48, 0.00, 100, 100), (9.93, 0.00, 100, 100)),
    "Random": ((9.58, 9.45, 15.9, 21.4), (9.77, 9.23, 16.3, 22.0), (9.93, 9.77, 13.2, 18.3)),
    "Teacher-forcing": ((10.95, 8.01, 27.1, 36.7), (10.67, 8.61, 19.6, 29.1), None),
    "Student-forcing": ((11.33, 6.01, 38.6, 52.9), (8.39, 7.81, 21.8, 28.4), (8.13, 7.85, 20.4, 26.6)),
    "XE": ((11.51, 5.79, 40.2, 54.1), (8.94, 7.97, 21.3, 28.7), (9.37, 7.82, 22.1, 30.1)),
    "Model-free RL": ((10.88, 5.82, 41.9, 53.5), (8.75, 7.88, 21.5, 28.9), (8.83, 7.76, 23.1, 30.2)),
    "RPA": ((8.46, 5.56, 42.9, 52.6), (7.22, 7.65, 24.6, 31.8), (9.15, 7.53, 25.3, 32.5)),
}
# Table 2 of the paper: model-free RL with each reward; it prints NE, SR and OSR (no TL).
TABLE2_PRINTED = {  # row: (Val Seen, Val Unseen), each (NE, SR, OSR)
    "Global Distance": ((6.17, 35.5, 45.1), (8.20, 19.0, 25.6)),
    "Success": ((6.21, 37.8, 43.2), (8.17, 21.3, 26.7)),
    "Discounted": ((5.79, 40.5, 52.8), (7.74, 20.4, 28.5)),
    "Discounted & Success": ((5.82, 41.9, 53.5), (7.88, 21.5, 28.9)),
}
PAPER_TABLE1 = {row: {s: dict(zip(PAPER_COLUMNS, v)) for s, v in zip(PAPER_SPLITS, printed) if v}
                for row, printed in TABLE1_PRINTED.items()}
PAPER_TABLE2 = {row: {s: dict(zip(("NE", "SR", "OSR"), v)) for s, v in zip(SPLITS, printed)}
                for row, printed in TABLE2_PRINTED.items()}


# ----------------------------------------------------------------------------------------------------------
# Reading run directories: where bad input is refused. A malformed file, or runs that are not the seeds of one
# experiment, is an E.DataError, which main prints on one line before it exits 2.


def read_json(path):
    """E.read_json, or None when the file is missing."""
    return E.read_json(path) if os.path.isfile(path) else None


def read_log(path):
    """The rows of a log.jsonl ([] when there is none); a last line cut short (a run killed while it wrote) is
    left out, a bad line before it is an error."""
    lines = []
    if os.path.isfile(path):
        with open(path) as f:
            lines = [line for line in f if line.strip()]
    rows = []
    for k, line in enumerate(lines):
        try:
            rows.append(json.loads(line))
        except ValueError:
            if k + 1 < len(lines):
                raise E.DataError("%s, line %d, is not JSON" % (path, k + 1)) from None
    return rows


def measurement(run, rel):
    m = read_json(os.path.join(run, rel))
    return {"source": rel, "metrics": m if isinstance(m, dict) else None}


def row_measurements(run, kind, name):
    """Our measurements of one table row, {variant: {split: measurement}}: a baseline has one variant, a
    training run its last and best checkpoints, a row of the paper's only none."""
    if kind == "baseline":
        return {"measured": {s: measurement(run, "baseline_%s_%s.json" % (name, s)) for s in SPLITS}}
    if kind == "run":
        return {w: {s: measurement(run, "eval/%s_%s_%s.metrics.json" % (name, w, s)) for s in SPLITS}
                for w in ("last", "best")}
    return {}


def checkpoints(run):
    """{"rpa/best.pt": {"config", "iteration"}, ...} of every checkpoint that loads, as training saved them:
    best.pt holds the iteration rpa.train_policy chose. torch is imported only where there are checkpoints."""
    paths = sorted(glob.glob(os.path.join(run, "*", "best.pt")) + glob.glob(os.path.join(run, "*", "last.pt")))
    if not paths:
        return {}
    import torch

    info = {}
    for p in paths:
        try:
            ckpt = torch.load(p, map_location="cpu", weights_only=True)
            info[os.path.relpath(p, run)] = {"config": ckpt["config"], "iteration": ckpt["iteration"]}
        except Exception:  # a half-written checkpoint of a killed run: report the rest
            pass
    return info


def preset_of(config):
    """The preset of rpa.py whose sizes and budget the config has (per-phase and per-run fields aside)."""
    try:
        import rpa
    except ImportError:
        return "unknown (rpa.py does not import)"
    for name in rpa.PRESETS:
        want = rpa.dataclasses.asdict(rpa.make_config(name))
        if all(config.get(k) == v for k, v in want.items() if k not in RUN_FIELDS):
            return name
    return "custom (no preset of rpa.py matches the checkpoints' config)"


def stage_times(run):
    """Wall seconds (done.json, summed over resumes) and iterations (log.jsonl) of each training stage."""
    out = {}
    for name in STAGES:
        done = read_json(os.path.join(run, name, "done.json"))
        log = read_log(os.path.join(run, name, "log.jsonl"))
        if done is not None or log:
            out[name] = {"seconds": done.get("seconds") if done else None,
                         "iterations": log[-1]["iteration"] if log else 0, "done": done is not None}
    return out


def eval_seconds(run):
    """Model time of the greedy evaluations, from the lines 'PATH SPLIT: N episodes in S s' of eval/log.txt."""
    path = os.path.join(run, "eval", "log.txt")
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        times = [float(m.group(1)) for m in re.finditer(r": \d+ episodes in ([0-9.]+) s", f.read())]
    return sum(times) if times else None


def numpy_check(run):
    """The RPA best checkpoint run by infer_numpy.py against the same by PyTorch: every metric within
    NUMPY_TOL, and the same trajectories where both results files are there."""
    splits = {}
    for s in SPLITS:
        np_m = read_json(os.path.join(run, "eval", "numpy_rpa_best_%s.metrics.json" % s))
        pt_m = read_json(os.path.join(run, "eval", "rpa_best_%s.metrics.json" % s))
        if np_m is None or pt_m is None:
            splits[s] = "not run" if np_m is None else "no PyTorch metrics to compare with"
            continue
        diff = {k: (pt_m.get(k), np_m.get(k)) for k in sorted(set(pt_m) | set(np_m))
                if not (isinstance(pt_m.get(k), (int, float)) and isinstance(np_m.get(k), (int, float))
                        and abs(pt_m[k] - np_m[k]) <= NUMPY_TOL)}
        splits[s] = {"differ": diff, "trajectories": compare_trajectories(
            os.path.join(run, "eval", "rpa_best_%s.results.json" % s),
            os.path.join(run, "eval", "numpy_rpa_best_%s.results.json" % s))}
    if all(v == "not run" for v in splits.values()):
        return {"status": "not run", "splits": splits}
    ok = all(isinstance(v, dict) and not v["differ"] and not v["trajectories"].startswith("differ")
             for v in splits.values())
    return {"status": "equal" if ok else "differ", "splits": splits}


def compare_trajectories(pt_path, np_path):
    pt, nq = read_json(pt_path), read_json(np_path)
    if pt is None or nq is None:
        return "not compared (a results file is missing)"
    pt, nq = (sorted(x, key=lambda r: r["instr_id"]) for x in (pt, nq))
    if [r["instr_id"] for r in pt] != [r["instr_id"] for r in nq]:
        return "differ: not the same instruction ids"
    for a, b in zip(pt, nq):
        if len(a["trajectory"]) != len(b["trajectory"]) or any(
                p[0] != q[0] or abs(p[1] - q[1]) > NUMPY_TOL or abs(p[2] - q[2]) > NUMPY_TOL
                for p, q in zip(a["trajectory"], b["trajectory"])):
            return "differ: first at %s" % a["instr_id"]
    return "identical (%d episodes)" % len(pt)


def diagnostics(run, name, split):
    """action_stats of the last checkpoint of a run on a split, with its SR, and SR with the instructions
    shuffled; None when its results file is missing."""
    rel = "eval/%s_last_%s.results.json" % (name, split)
    results = read_json(os.path.join(run, rel))
    if results is None:
        return None
    try:
        d = dict(action_stats([derive_actions(r["trajectory"]) for r in results]), source=rel)
    except E.DataError as err:
        raise E.DataError("%s: %s" % (os.path.join(run, rel), err)) from None
    m = read_json(os.path.join(run, "eval", "%s_last_%s.metrics.json" % (name, split))) or {}
    sh = read_json(os.path.join(run, "eval", "%s_last_%s.shuffled.metrics.json" % (name, split))) or {}
    d["values"]["SR"], d["values"]["SR_shuffled"] = m.get("SR"), sh.get("SR")
    return d


def envmodel_check(run):
    """Next-state MSE on val_unseen at the last validation of envmodel/log.jsonl: the model, the mean
    next state and a copy of the current state, overall and per action; ratio = model / the better
    baseline (None where a baseline is missing or exact). None when no validation is logged."""
    rows = [r for r in read_log(os.path.join(run, "envmodel", "log.jsonl")) if "val_unseen" in r.get("val", {})]
    if not rows:
        return None
    v = rows[-1]["val"]["val_unseen"]

    def entry(model, mean_state, copy_state, n=None):
        base = [b for b in (mean_state, copy_state) if b is not None]
        ratio = model / min(base) if model is not None and len(base) == 2 and min(base) > 0 else None
        return {"model": model, "mean_state": mean_state, "copy_state": copy_state, "ratio": ratio, "n": n}

    out = {"iteration": rows[-1]["iteration"],
           "overall": entry(v["l_transition"], v.get("mean_state"), v.get("copy_state"))}
    per_action = v.get("per_action") or {}
    for a in E.ACTIONS:
        if a in per_action:
            p = per_action[a]
            out[a] = entry(p.get("model"), p.get("mean_state"), p.get("copy_state"), p.get("n"))
    return out


def read_run(run):
    """What one run directory measured, and who it is: preset, features and seed from its checkpoints,
    else from its name <preset>-<features>-s<seed>."""
    ckpts = checkpoints(run)
    configs = [c["config"] for c in ckpts.values()]
    main = ckpts.get("rpa/best.pt", {}).get("config") or (configs[0] if configs else {})
    name = RUN_NAME.match(os.path.basename(os.path.abspath(run)))
    seeds = sorted({c["seed"] for c in configs})
    episodes = {s: sorted(glob.glob(os.path.join(run, "eval", "*_%s.results.json" % s))) for s in SPLITS}
    return {
        "run_dir": os.path.abspath(run),
        "preset": preset_of(main) if main else (name and name["preset"]) or "unknown (no checkpoint)",
        "features": main.get("features") or (name and name["features"]),
        "seeds_in_checkpoints": seeds,
        "seed": seeds[0] if len(seeds) == 1 else (int(name["seed"]) if name and not seeds else None),
        "val_max": main.get("val_max"),
        "config": main,
        "ablation": any(os.path.isdir(os.path.join(run, n)) for n in ABLATION_RUNS),
        "checkpoints": {n: {"best_iteration": ckpts.get(n + "/best.pt", {}).get("iteration"),
                            "last_iteration": ckpts.get(n + "/last.pt", {}).get("iteration")} for n in POLICY_RUNS},
        "tables": {t: {label: row_measurements(run, kind, name) for label, kind, name, _ in rows}
                   for t, rows in (("table1", TABLE1), ("table2", TABLE2))},
        "stages": stage_times(run),
        "evaluation_seconds": eval_seconds(run),
        "episodes": {s: len(read_json(files[0])) for s, files in episodes.items() if files},  # instructions
        "numpy_check": numpy_check(run),
        "diagnostics": {n: {s: diagnostics(run, n, s) for s in SPLITS} for n in TRAINED_RUNS},
        "envmodel": envmodel_check(run),
    }


def read_runs(dirs, out=None):
    """read_run of each run directory, sorted by seed, and the folder the report goes to (default: the one run
    directory, or the common name of several without -s<seed>). Several must be the seeds of one experiment."""
    for d in dirs:
        if not os.path.isdir(d):
            raise E.DataError("%s is not a run directory" % d)
    stems = {re.sub(r"-s\d+$", "", os.path.normpath(d)) for d in dirs}
    named = len(stems) == 1 and all(re.search(r"-s\d+$", os.path.normpath(d)) for d in dirs)
    if not out and len(dirs) > 1 and not named:
        raise E.DataError("several run directories not all named <name>-s<seed>: give --out")
    out = out or (dirs[0] if len(dirs) == 1 else stems.pop())
    runs = [read_run(d) for d in dirs]
    if len(runs) == 1:
        return runs, out
    for r in runs:
        if r["seed"] is None:
            raise E.DataError("cannot tell the seed of %s (checkpoints: %s; name not <preset>-<features>-s<seed>)"
                              % (r["run_dir"], r["seeds_in_checkpoints"] or "none"))
    for key in ("preset", "features"):
        if len({r[key] for r in runs}) > 1:
            raise E.DataError("the runs differ in %s: %s" % (key, ", ".join("%s %s" % (r["run_dir"], r[key])
                                                                             for r in runs)))
    configs = [r["config"] for r in runs if r["config"]]
    differ = sorted({k for c in configs for k in set(c) | set(configs[0])
                     if k not in RUN_FIELDS and c.get(k) != configs[0].get(k)})
    if differ:
        raise E.DataError("the runs' checkpoints differ in %s" % ", ".join(differ))
    seeds = [r["seed"] for r in runs]
    if len(set(seeds)) < len(seeds):
        raise E.DataError("seed %s repeats: %s" % (next(s for s in seeds if seeds.count(s) > 1), ", ".join(
            "%s seed %s" % (r["run_dir"], r["seed"]) for r in runs)))
    return sorted(runs, key=lambda r: r["seed"]), out


# ----------------------------------------------------------------------------------------------------------
# Diagnostics of a trained policy, from its trajectories


NO_OP = "no-op"  # a pose that does not change in mid-episode: camera up at the top or down at the bottom
ACTION_KINDS = E.ACTIONS + (NO_OP,)
MOVES = {(1, 0): "right", (-1, 0): "left", (0, 1): "up", (0, -1): "down"}  # (heading, elevation) in steps
UNDO = {"left": "right", "right": "left"}


def derive_actions(trajectory, tol=1e-6):
    """The actions of one episode, read from its poses [[viewpoint_id, heading, elevation], ...] (the start pose,
    then one after every action: E.R2RBatch.trajectories). Another viewpoint is forward; heading +-30 degrees
    (mod 360) right or left, elevation +-30 degrees up or down; the same pose is stop when it is the last, else
    NO_OP: only a camera up at the top or down at the bottom leaves the pose unchanged (forward is masked where
    no location is ahead), and the episode went on. Any other change is not one action: E.DataError."""
    actions = []
    for k, (p, q) in enumerate(zip(trajectory[:-1], trajectory[1:])):
        dh, de = float(E.wrap(q[1] - p[1])), q[2] - p[2]
        move = [a for (h, e), a in MOVES.items() if abs(dh - h * E.HEADING_STEP) <= tol
                and abs(de - e * E.HEADING_STEP) <= tol]
        if q[0] != p[0]:
            actions.append("forward")
        elif move:
            actions.append(move[0])
        elif abs(dh) <= tol and abs(de) <= tol:
            actions.append("stop" if k + 2 == len(trajectory) else NO_OP)
        else:
            raise E.DataError("poses %d and %d (%r -> %r) are not one action" % (k, k + 1, p, q))
    return actions


def action_stats(episodes):
    """Diagnostics of a list of action lists: shares of each action, share of turns that undo the previous
    action, episode lengths (actions per episode), share of episodes that stop within two actions."""
    flat = [a for acts in episodes for a in acts]
    turns = [(prev, a) for acts in episodes for prev, a in zip([None] + acts[:-1], acts) if a in UNDO]
    lengths = np.array([len(acts) for acts in episodes], dtype=float)
    values = {"share_%s" % a: (flat.count(a) / len(flat) if flat else None) for a in ACTION_KINDS}
    values["turn_undo_share"] = sum(prev == UNDO[a] for prev, a in turns) / len(turns) if turns else None
    values["stop_within_2"] = float(np.mean(["stop" in acts[:2] for acts in episodes])) if episodes else None
    for name, q in (("length_mean", None), ("length_median", 50), ("length_p10", 10), ("length_p90", 90)):
        values[name] = None if not episodes else float(lengths.mean() if q is None else np.percentile(lengths, q))
    hist = {str(n): int(c) for n, c in zip(*np.unique(lengths.astype(int), return_counts=True))}
    return {"episodes": len(episodes), "actions": len(flat), "turns": len(turns), "length_histogram": hist,
            "values": values}


# ----------------------------------------------------------------------------------------------------------
# Over the seeds: results.json


def summarize(values):
    """{"mean", "std", "n"} of the numbers among values (None where a seed has none); std: the sample standard
    deviation (ddof=1), None below two numbers."""
    v = [float(x) for x in values if isinstance(x, (int, float)) and not isinstance(x, bool)]
    return {"mean": float(np.mean(v)) if v else None, "std": float(np.std(v, ddof=1)) if len(v) >= 2 else None,
            "n": len(v)}


def summaries(dicts, keys=None):
    """summarize of each key over one dict a seed (None where a seed has none); keys: all of theirs, sorted."""
    keys = keys or sorted({k for d in dicts if d for k in d})
    return {k: summarize([d.get(k) if d else None for d in dicts]) for k in keys}


def with_seeds(runs, values):
    """Each seed's value with its seed in it; {"seed", "status": "not run"} where it has none."""
    return [dict(v, seed=r["seed"]) if v else {"seed": r["seed"], "status": "not run"} for r, v in zip(runs, values)]


def combine_cell(runs, cells):
    """One cell of ours over the seeds, from each seed's measurement: metrics, the file's own with one seed,
    else the mean of each metric over the seeds that have it; std and n of each metric."""
    ms = [c["metrics"] for c in cells]
    stats = summaries(ms)
    mean = {k: s["mean"] for k, s in stats.items()} if any(m is not None for m in ms) else None
    return {"source": cells[0]["source"], "metrics": ms[0] if len(ms) == 1 else mean,
            "std": {k: s["std"] for k, s in stats.items()}, "n": {k: s["n"] for k, s in stats.items()},
            "per_seed": [{"seed": r["seed"], "metrics": m} for r, m in zip(runs, ms)]}


def build_table(runs, rows, printed_table, key):
    """Table 1 or 2: each row with our cells (combine_cell) and the paper's, as printed and in our units
    (fractions for SR-like metrics), so that results.json compares like with like."""
    table = []
    for label, kind, name, prow in rows:
        if name in OPTIONAL_RUNS and not any(os.path.isdir(os.path.join(r["run_dir"], name)) for r in runs):
            continue
        ours = {w: {s: combine_cell(runs, [r["tables"][key][label][w][s] for r in runs]) for s in SPLITS}
                for w in runs[0]["tables"][key][label]}
        printed = printed_table.get(prow, {}) if prow else {}
        paper = {s: {k: (v / 100.0 if k in PERCENT else v) for k, v in printed.get(s, {}).items()}
                 for s in PAPER_SPLITS}
        table.append({"row": label, "name": name, "kind": kind, "paper_row": prow, "ours": ours, "paper": paper,
                      "paper_printed": printed})
    return table


def missing_cells(results):
    """Every cell of ours (table, row, variant, split, metric, and the seed with several) that no
    measurement file fills."""
    several = len(results["seeds_of_runs"]) > 1
    missing = []
    for title, table in (("Table 1", results["table1"]), ("Table 2", results["table2"] or [])):
        for row in table:
            for variant, splits in row["ours"].items():
                for split, cell in splits.items():
                    for one in cell["per_seed"]:
                        for col in COLUMNS:
                            if one["metrics"] is None or not isinstance(one["metrics"].get(col), (int, float)):
                                missing.append("%s | %s | %s | %s | %s" % (title, row["row"], variant, split, col)
                                               + (" | seed %s" % one["seed"] if several else ""))
    if results["numpy_check"]["status"] != "equal":
        missing.append("NumPy check | %s" % results["numpy_check"]["status"])
    return missing


def combine_stages(runs):
    out = {}
    for name in STAGES:
        per = [r["stages"].get(name) for r in runs]
        if any(per):
            st = summaries(per, ("seconds", "iterations"))
            out[name] = {"seconds": st["seconds"]["mean"], "seconds_std": st["seconds"]["std"],
                         "iterations": st["iterations"]["mean"], "done": all(p and p["done"] for p in per),
                         "per_seed": with_seeds(runs, per)}
    return out


def combine_numpy(runs):
    status = [r["numpy_check"]["status"] for r in runs]
    if "differ" in status:
        overall = "differ"
    elif len(set(status)) == 1:  # all equal, or none run
        overall = status[0]
    else:
        overall = "not run for seed %s" % ", ".join(str(r["seed"]) for r, s in zip(runs, status) if s != "equal")
    return {"status": overall, "tolerance": NUMPY_TOL, "per_seed": with_seeds(runs, [r["numpy_check"] for r in runs])}


def combine_diagnostics(runs, name, split):
    per = [r["diagnostics"][name][split] for r in runs]
    return {"source": "eval/%s_last_%s.results.json" % (name, split),
            "summary": summaries([d and d["values"] for d in per]), "per_seed": with_seeds(runs, per)}


def feature_note(features):
    if features == "geometry":
        return ("geometry: the state features are geometric features computed from the navigation (connectivity) "
                "graphs by env_r2r.py, NOT the paper's ResNet-152 image features; the numbers are not comparable "
                "with the paper's")
    if features == "none":
        return "none: all-zero state features (a language-only ablation, not the paper's setting)"
    if features and features.startswith("resnet"):
        return "%s: ResNet-152 image features, the paper's setting" % features
    return "unknown (no checkpoint to read it from)"


def git_commit(root):
    def git(*args):
        return subprocess.run(["git", "-C", root, *args], capture_output=True, text=True, check=True).stdout.strip()
    try:
        dirty = git("status", "--porcelain", "--untracked-files=no")
        return git("rev-parse", "--short", "HEAD") + (" (with uncommitted changes)" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"


def machine():
    cpu = platform.processor() or platform.machine()
    if os.path.isfile("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    try:
        import torch

        gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none"
    except ImportError:
        gpu = "none"
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"platform": platform.platform(), "cpu": cpu, "cores": cores, "gpu": gpu,
            "python": platform.python_version()}


def collect(runs, wall=None, commit=None, report_command=None):
    """Everything the report says, as one JSON-able dict (results.json), over read_runs' runs."""
    first, seeds = runs[0], [r["seed"] for r in runs]
    ablation = any(r["ablation"] for r in runs)
    env = [r["envmodel"] for r in runs]
    results = {
        "run_dirs": [r["run_dir"] for r in runs],
        "seeds_of_runs": seeds,
        "std": STD_NOTE,
        "preset": first["preset"],
        "features": first["features"],
        "feature_note": feature_note(first["features"]),
        "seeds": (first["seeds_in_checkpoints"] or [s for s in seeds if s is not None]) if len(runs) == 1 else seeds,
        "val_max": first["val_max"],
        "commit": commit or git_commit(os.path.dirname(os.path.abspath(__file__))),
        "command": {"train": "PRESET=%s FEATURES=%s %s%s bash train.sh" % (
                        first["preset"] if re.fullmatch(r"\w+", first["preset"]) else "?", first["features"] or "?",
                        "SEED=%s" % seeds[0] if len(seeds) == 1 else
                        'SEEDS="%s"' % " ".join(map(str, seeds)), " ABLATION=rewards" if ablation else ""),
                    "report": report_command},
        "machine": machine(),
        "wall": {"stages": combine_stages(runs), "train_sh_seconds": wall,
                 "evaluation_seconds": summarize([r["evaluation_seconds"] for r in runs])},
        "units": "TL and NE in metres; SR, OSR, SPL, nDTW, SDTW, CLS and the diagnostics' shares as fractions "
                 "(percent in results.md)",
        "checkpoints": {n: {k: [r["checkpoints"][n][k] for r in runs] for k in ("best_iteration", "last_iteration")}
                        for n in POLICY_RUNS if any(r["checkpoints"][n]["last_iteration"] or
                                                    r["checkpoints"][n]["best_iteration"] for r in runs)},
        "episodes": first["episodes"],
        "table1": build_table(runs, TABLE1, PAPER_TABLE1, "table1"),
        "table2": build_table(runs, TABLE2, PAPER_TABLE2, "table2") if ablation else None,
        "diagnostics": {n: {s: combine_diagnostics(runs, n, s) for s in SPLITS} for n in TRAINED_RUNS},
        "envmodel": {"split": "val_unseen", "target_ratio": ENVMODEL_TARGET,
                     "summary": {k: summaries([p and p.get(k) for p in env], ENVMODEL_COLUMNS)
                                 for k in ("overall",) + E.ACTIONS if any(p and k in p for p in env)},
                     "per_seed": with_seeds(runs, env)},
        "numpy_check": combine_numpy(runs),
    }
    results["missing"] = missing_cells(results)
    return results


# ----------------------------------------------------------------------------------------------------------
# Plots (matplotlib, Agg: no display needed)


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, path, dpi=100):
    fig.savefig(path, dpi=dpi)
    pyplot().close(fig)
    return "ok"


def not_run_png(path, title, reason):
    """A placeholder figure, so that results.md never links to a file that is not there."""
    fig, ax = pyplot().subplots(figsize=(6, 2.5))
    ax.axis("off")
    ax.text(0.5, 0.5, "%s\nnot run: %s" % (title, reason), ha="center", va="center", wrap=True)
    save(fig, path, dpi=80)  # no tight_layout: nothing to lay out
    return "not run: " + reason


def plot_envmodel(runs, path):
    """The paper's Figure 3: l_transition and l_reward over iterations, train per iteration, val points; beside
    the val l_transition, dashed and dotted, the MSE of the mean next state and of a copy of the current
    state on the same transitions (logs that lack them draw without)."""
    logs = [rows for rows in (read_log(os.path.join(r["run_dir"], "envmodel", "log.jsonl")) for r in runs) if rows]
    if not logs:
        return not_run_png(path, "environment model losses", "no envmodel/log.jsonl")
    fig, axes = pyplot().subplots(1, 2, figsize=(12, 4.5))
    for ax, key, title in zip(axes, ("l_transition", "l_reward"), ("transition loss (next-state MSE)", "reward loss")):
        for j, rows in enumerate(logs):
            alpha = 1.0 if j == 0 else 0.5
            label = lambda what: what if j == 0 else None  # noqa: E731  one legend entry for all seeds
            ax.plot([r["iteration"] for r in rows], [r[key] for r in rows], color="0.6", lw=0.8, alpha=alpha,
                    label=label("train (per iteration)"))
            for k, (split, style) in enumerate(zip(SPLITS, ("o-", "s-"))):
                val = [(r["iteration"], r["val"][split]) for r in rows if split in r.get("val", {})]
                if not val:
                    continue
                ax.plot([i for i, _ in val], [v[key] for _, v in val], style, ms=4, color="C%d" % k, alpha=alpha,
                        label=label("%s, model" % split if key == "l_transition" else split))
                if key != "l_transition":
                    continue
                for base, ls in (("mean_state", "--"), ("copy_state", ":")):
                    pts = [(i, v[base]) for i, v in val if v.get(base) is not None]
                    if pts:
                        ax.plot(*zip(*pts), ls, lw=1.5, color="C%d" % k, alpha=alpha,
                                label=label("%s, %s" % (split, base.replace("_", " "))))
        ax.set(xlabel="iteration", ylabel=key, title=title)
        ax.legend(fontsize=7)
    fig.suptitle("Environment model learning (MSE on the randomized teacher's transitions; dashed: mean next "
                 "state, dotted: copy of the current state%s)" % ("; one set of lines per seed" if len(logs) > 1
                                                                   else ""), fontsize=10)
    fig.tight_layout()
    return save(fig, path)


def plot_val_sr(runs, path, val_max):
    """Validation SR of every policy phase over iterations, a star at the iteration its best.pt holds."""
    several = len(runs) > 1
    logs = [(name, r["checkpoints"][name]["best_iteration"],
             [x for x in read_log(os.path.join(r["run_dir"], name, "log.jsonl")) if "val" in x])
            for name in POLICY_RUNS for r in runs]
    logs = [x for x in logs if x[2]]
    if not logs:
        return not_run_png(path, "validation SR", "no policy phase has logged a validation")
    fig, axes = pyplot().subplots(1, 2, figsize=(11, 4), sharey=True)
    color = {name: "C%d" % k for k, name in enumerate(dict.fromkeys(n for n, _, _ in logs))}
    for ax, split in zip(axes, SPLITS):
        seen = set()
        for name, best, rows in logs:
            pts = [(r["iteration"], 100 * r["val"][split]["SR"]) for r in rows if split in r["val"]]
            if not pts:
                continue
            ax.plot(*zip(*pts), "o-", ms=3, lw=1 if several else 1.5, color=color[name],
                    label=None if name in seen else name)
            seen.add(name)
            if best in dict(pts):
                ax.plot([best], [dict(pts)[best]], "*", ms=12, color=color[name])
        ax.set(title=split, xlabel="iteration")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("SR (%)")
    axes[1].legend(title="phase (star: best.pt)", fontsize=8)
    sub = "the first %d instructions of each split" % val_max if val_max else "all instructions"
    fig.suptitle("Validation success rate during training (%s%s)" % (sub, "; one line per seed" if several else ""))
    fig.tight_layout()
    return save(fig, path)


def pick_episode(results, tasks, data_dir):
    """The first episode of the results file that succeeds (NE < 3 m), else the first: ((result, task, k,
    metrics, (ids, pos, adj)), why); (None, why) when no episode is in the tasks."""
    by_path = {str(t["path_id"]): t for t in tasks}
    graphs, first = {}, None
    for r in results:
        pid, k = r["instr_id"].rsplit("_", 1)
        t = by_path.get(pid)
        if t is None:
            continue
        if t["scan"] not in graphs:
            ids, pos, adj, _ = E.read_connectivity(data_dir, t["scan"])
            w = np.where(adj, np.linalg.norm(pos[:, None] - pos[None], axis=-1), np.inf)
            graphs[t["scan"]] = (ids, pos, adj, E.shortest_paths(w)[0], {v: i for i, v in enumerate(ids)})
        ids, pos, adj, dist, index = graphs[t["scan"]]
        try:
            pred, ref = [index[p[0]] for p in r["trajectory"]], [index[v] for v in t["path"]]
        except KeyError:
            continue
        m = E.path_metrics(pred, ref, lambda a, b: dist[a, b])
        pick = (r, t, int(k), m, (ids, pos, adj))
        first = first or pick
        if m["SR"] == 1.0:
            return pick, "the first val_unseen episode the RPA best checkpoint completes successfully"
    return first, "the first val_unseen episode (the RPA best checkpoint succeeds on none)"


def plot_episode(run, path, data_dir):
    """The paper's Figure 5: one episode top-down on its scan's graph, the annotated path against the agent's."""
    results = read_json(os.path.join(run, "eval", "rpa_best_val_unseen.results.json"))
    if not results:
        return not_run_png(path, "RPA episode", "no eval/rpa_best_val_unseen.results.json"), None
    try:
        data_dir = E.resolve_data_dir(data_dir)
        tasks = E.load_tasks(data_dir, "val_unseen")
    except E.DataError as err:  # no R2R data here: this plot is not run, the report still is
        return not_run_png(path, "RPA episode", str(err)), None
    picked, why = pick_episode(results, tasks, data_dir)
    if picked is None:
        return not_run_png(path, "RPA episode", "no episode of the results file is in the val_unseen tasks"), None
    r, t, k, m, (ids, pos, adj) = picked
    index = {v: i for i, v in enumerate(ids)}
    agent = [index[p[0]] for p in r["trajectory"]]
    agent = [a for j, a in enumerate(agent) if j == 0 or a != agent[j - 1]]  # turns in place drawn once
    ref = [index[v] for v in t["path"]]
    xy = pos[:, :2]  # top-down: pose[3], pose[7]
    w, h = np.ptp(xy, 0) + 1.0
    fig, ax = pyplot().subplots(figsize=(9, float(np.clip(9 * h / w, 4, 11)) + 1.2))
    from matplotlib.collections import LineCollection

    i, j = np.nonzero(np.triu(adj))
    ax.add_collection(LineCollection(np.stack([xy[i], xy[j]], 1), colors="0.85", linewidths=0.8, zorder=1))
    ax.scatter(xy[:, 0], xy[:, 1], s=8, color="0.75", zorder=2, label="viewpoints")
    ax.plot(xy[ref, 0], xy[ref, 1], "o-", color="C0", lw=3, ms=6, zorder=3, label="annotated path")
    ax.plot(xy[agent, 0], xy[agent, 1], "o--", color="C1", lw=2, ms=4, zorder=4, label="agent (RPA, best)")
    ax.plot(*xy[ref[0]], "s", color="green", ms=13, zorder=5, label="start")
    ax.plot(*xy[ref[-1]], "*", color="red", ms=18, zorder=5, label="goal")
    ax.plot(*xy[agent[-1]], "X", color="C1", ms=12, zorder=6, label="agent stops")
    ax.set(aspect="equal", xlabel="x (m)", ylabel="y (m)")
    ax.legend(loc="best", fontsize=8)
    instr = t["instructions"][k]
    ax.set_title("%s\n%s, scan %s: NE %.2f m, %s" % (textwrap.fill(instr, 90), r["instr_id"], t["scan"], m["NE"],
                                                     "success" if m["SR"] else "failure"), fontsize=9)
    fig.tight_layout()
    return save(fig, path), {"instr_id": r["instr_id"], "scan": t["scan"], "instruction": instr, "why": why,
                             "NE": m["NE"], "SR": m["SR"]}


# ----------------------------------------------------------------------------------------------------------
# results.md: every number of ours by fmt (one metric) or stat_md (a mean ± std over seeds), every table by md_table


def fmt(v, col, printed=False):
    """TL, NE: metres, two decimals. SR-like: percent, one decimal. The paper's (printed) in its own units."""
    if v is None:
        return "–"
    if printed:
        return "%.2f" % v if col in ("TL", "NE") else "%.1f" % v
    return "%.1f" % (100 * v) if col in PERCENT else "%.2f" % v


def decimals(d, scale=1):
    return lambda v: "%.*f" % (d, scale * v)


PCT, F1, F2, F4 = decimals(1, 100), decimals(1), decimals(2), decimals(4)


def stat_md(s, f, of):
    """A number of ours over `of` seeds, s = {"mean", "std", "n"}, each by the formatter f: the mean, ± the
    std with several seeds, "(n of N seeds)" where some seeds lack it; "–" where there is none."""
    if not s or s["mean"] is None:
        return "–"
    text = f(s["mean"]) + (" ± " + f(s["std"]) if s["std"] is not None else "")
    return text + (" (%d of %d seeds)" % (s["n"], of) if s["n"] is not None and s["n"] < of else "")


def cell_md(cell, col):
    if cell["metrics"] is None:
        return "not run"
    s = {"mean": cell["metrics"].get(col), "std": cell["std"].get(col), "n": cell["n"].get(col)}
    return stat_md(s, lambda v: fmt(v, col), len(cell["per_seed"]))


def md_table(head, align, rows):
    """The lines of a markdown table: head and each row a list of cells; align a letter a column, l or r."""
    def line(cells):
        return "|" + "".join(" %s |" % c if c else " |" for c in cells)
    return [line(head), "|" + "".join("---|" if a == "l" else "---:|" for a in align)] + [line(r) for r in rows]


def iterations(its):
    its = [i for i in dict.fromkeys(its) if i]
    return " (iteration%s %s)" % ("s" if len(its) > 1 else "", ", ".join(map(str, its))) if its else ""


def table_md(table, checkpoints, seeds=None):
    """Table 1 or 2: each row of the paper's, then ours (mean ± std over the seeds); with seeds, instead,
    each seed's value of every variant that a seed has."""
    rows = []
    for row in table:
        if seeds is None:
            printed = row["paper_printed"]
            rows.append([row["row"], "paper"] + [fmt(printed.get(s, {}).get(c), c, True) for s in SPLITS
                                                 for c in COLUMNS])
        for variant, splits in row["ours"].items():
            if seeds is None:
                its = iterations(checkpoints.get(row["name"], {}).get("%s_iteration" % variant, []))
                label = "ours" if variant == "measured" else "ours, %s%s" % (variant, its)
                rows.append([row["row"], label] + [cell_md(splits[s], c) for s in SPLITS for c in COLUMNS])
            elif any(one["metrics"] is not None for s in SPLITS for one in splits[s]["per_seed"]):
                for k, seed in enumerate(seeds):
                    ms = [splits[s]["per_seed"][k]["metrics"] for s in SPLITS]
                    rows.append([row["row"], "seed %s, %s" % (seed, variant)]
                                + ["not run" if m is None else fmt(m.get(c), c) for m in ms for c in COLUMNS])
    head = ["model", "row"] + ["%s %s" % (s.replace("val_", ""), c) for s in SPLITS for c in COLUMNS]
    return md_table(head, "ll" + "r" * len(SPLITS) * len(COLUMNS), rows)


BEHAVIOUR = [("turns undoing the previous action", "turn_undo_share", PCT), ("mean length", "length_mean", F2),
             ("median", "length_median", F1), ("p10", "length_p10", F1), ("p90", "length_p90", F1),
             ("stops within 2 actions", "stop_within_2", PCT), ("SR", "SR", PCT)]


def diagnostics_md(diag, n_seeds):
    """The table of action shares and the table of behaviour, each a row a run and split."""
    acts, beh = [], []
    for name in TRAINED_RUNS:
        for s in SPLITS:
            sm = diag[name][s]["summary"]
            if not sm:
                acts.append([name, s] + ["not run"] * len(ACTION_KINDS))
                beh.append([name, s] + ["not run"] * (len(BEHAVIOUR) + 1))
                continue
            acts.append([name, s] + [stat_md(sm.get("share_" + a), PCT, n_seeds) for a in ACTION_KINDS])
            shuffled = stat_md(sm["SR_shuffled"], PCT, n_seeds) if sm.get("SR_shuffled", {}).get("n") else "not run"
            beh.append([name, s] + [stat_md(sm.get(key), f, n_seeds) for _, key, f in BEHAVIOUR] + [shuffled])
    return (md_table(["model", "split"] + list(ACTION_KINDS), "ll" + "r" * len(ACTION_KINDS), acts),
            md_table(["model", "split"] + [h for h, _, _ in BEHAVIOUR] + ["SR, instructions shuffled"],
                     "ll" + "r" * (len(BEHAVIOUR) + 1), beh))


def envmodel_md(env, n_seeds):
    sm = env["summary"]
    if not sm:
        return ["not run (no validation in envmodel/log.jsonl)."]
    rows = []
    for row, st in sm.items():
        r = st["ratio"]["mean"]
        exact = st["ratio"]["n"] == 0 and st["mean_state"]["n"] and st["copy_state"]["n"]  # no ratio: a baseline is 0
        rows.append(["all" if row == "overall" else row] + [stat_md(st[c], F4, n_seeds) for c in ENVMODEL_COLUMNS[:3]]
                    + ["– (a baseline is exact)" if exact else stat_md(st["ratio"], F2, n_seeds),
                       "–" if r is None else ("met" if r <= ENVMODEL_TARGET else "not met"),
                       "–" if st["n"]["mean"] is None else "%d" % round(st["n"]["mean"])])
    note = [] if sm["overall"]["mean_state"]["n"] else [
        "The log has no trivial predictors' MSE (written by an older rpa.py); the model's alone:", ""]
    return note + md_table(["transitions", "model", "mean next state", "copy of current state",
                            "model / min(baselines)", "target <= %g" % ENVMODEL_TARGET, "n"], "lrrrrlr", rows)


def numpy_md(nc, several):
    if nc["status"] == "equal":
        lines = ["NumPy metrics equal PyTorch (every metric within %g on %s)." % (NUMPY_TOL, " and ".join(SPLITS))]
    elif nc["status"] == "differ":
        lines = ["**FAIL: NumPy metrics differ from PyTorch.**"]
    else:
        lines = ["not run (no eval/numpy_rpa_best_*.metrics.json)." if nc["status"] == "not run" else nc["status"]]
    for one in nc["per_seed"]:
        for s, v in one["splits"].items():
            if isinstance(v, dict):
                v = "%s; trajectories %s" % ("all metrics equal" if not v["differ"] else "differ: " + ", ".join(
                    "%s PyTorch %r NumPy %r" % (k, a, b) for k, (a, b) in v["differ"].items()), v["trajectories"])
            lines.append("- %s%s: %s" % (s, ", seed %s" % one["seed"] if several else "", v))
    return lines


def duration(s, std=None):
    if s is None:
        return "not measured"
    text = "%d s (%dh%02dm)" % (s, s // 3600, s % 3600 // 60) if s >= 60 else "%d s" % s
    return text + (" ± %d s" % std if std is not None else "")


def wall_md(w):
    rows = []
    for name, st in w["stages"].items():
        sec, its = st["seconds"], st["iterations"]
        rows.append([name + ("" if st["done"] else " (not finished)"), "–" if its is None else "%d" % its,
                     duration(sec, st["seconds_std"]), "%.2f s" % (sec / its) if sec and its else "–"])
    rows += [["training stages, sum", "", duration(sum(st["seconds"] or 0 for st in w["stages"].values())), ""],
             ["greedy evaluation (model time, eval/log.txt)", "",
              duration(w["evaluation_seconds"]["mean"], w["evaluation_seconds"]["std"]), ""],
             ["this train.sh invocation (--wall)", "", duration(w["train_sh_seconds"]), ""]]
    return md_table(["stage", "iterations", "wall", "per iteration"], "lrrr", rows)


def render(res, plots, episode):
    nc, seeds = res["numpy_check"], res["seeds_of_runs"]
    n, several = len(seeds), len(seeds) > 1
    plural, seed_list = "s" if len(res["seeds"]) > 1 else "", ", ".join(map(str, res["seeds"])) or "unknown"
    vm = res["val_max"]  # None: no checkpoint to read it from
    validations = (" (on the first %d instructions of each split)" % vm if vm
                   else " (on all instructions)" if vm == 0 else "")
    lines = ["# Results: %s preset, %s features, seed%s %s" % (res["preset"], res["features"] or "unknown", plural,
                                                              seed_list), ""]
    if nc["status"] == "differ":
        lines += ["**FAIL: the NumPy inference of the RPA model does not reproduce the PyTorch metrics** "
                  "(see the NumPy check below).", ""]
    lines += [
        "- **Features:** %s" % res["feature_note"],
        "- **Preset:** %s; **seed%s:** %s; **commit:** %s" % (res["preset"], plural, seed_list, res["commit"]),
        "- **Command:** `%s`; this report: `%s`" % (res["command"]["train"], res["command"]["report"]),
        "- **Run directories:** %s" % ", ".join("`%s`" % d for d in res["run_dirs"]),
        "- **Machine** (that ran this report): %(platform)s; %(cpu)s, %(cores)s cores; GPU: %(gpu)s; Python %(python)s"
        % res["machine"],
        "- Splits: %s, greedy decoding. The paper's test split is scored only by the R2R evaluation server; we have "
        "no test scores, and its test columns are shown below for reference." % " and ".join(
            "%s (%s instructions)" % (s, "{:,}".format(res["episodes"][s]) if s in res["episodes"] else "?")
            for s in SPLITS),
        "- **last** is the checkpoint at the end of training: the main result. **best** is the checkpoint with the "
        "highest val_unseen SR among the periodic validations%s, so it is chosen on val_unseen and optimistic "
        "there." % validations,
    ]
    if several:
        lines.append("- Each cell of ours: mean ± sample standard deviation (ddof=1) over the %d seeds %s; each "
                     "seed's value is in the \"Per seed\" tables below and in results.json." % (
                         n, ", ".join(map(str, seeds))))
    acts, beh = diagnostics_md(res["diagnostics"], n)
    table2 = ["not run (train with `ABLATION=1 bash train.sh`: model-free RL with each of the four rewards)."]
    if res["table2"] is not None:
        table2 = table_md(res["table2"], res["checkpoints"]) + [
            "", "The paper's rows are from Table 2 of the paper, which gives NE, SR and OSR only. Discounted & "
            "Success is the Model-free RL row of Table 1 (the same run)."]
    lines += [
        "- TL and NE in metres, SR, OSR, SPL and nDTW in percent; \"–\": no number (the paper gives none, or has "
        "no such row); \"not run\": no measurement file.", "",
        "## Table 1: comparison with the baselines (the paper's Table 1)", "",
        *table_md(res["table1"], res["checkpoints"]), "",
        "The paper's rows are from Table 1 of the paper. Its Teacher-forcing and Student-forcing rows are the "
        "models of Anderson et al. (CVPR 2018); our Teacher-forcing row is our policy trained with cross-entropy "
        "and teacher forcing, and our XE is trained with student forcing (actions sampled from the policy), the "
        "paper's XE. Model-free RL, continued is the model-free policy trained on from Model-free RL's last "
        "checkpoint for as many iterations as RPA is, the comparison that gives both the same training; the "
        "paper has no such row. Stop is the agent that stops at once; the paper has no such row.", "",
        "The paper's test (unseen) split, for reference (Table 1 of the paper; no score of ours):", "",
        *md_table(["model"] + ["test " + c for c in PAPER_COLUMNS], "lrrrr", [
            [row] + [fmt(splits.get("test", {}).get(c), c, True) for c in PAPER_COLUMNS]
            for row, splits in PAPER_TABLE1.items()]), "",
        "## Table 2: reward shaping (the paper's Table 2)", "",
        *table2, "",
        "## Diagnostics of the trained policies", "",
        "The last checkpoint of each run, read from its trajectories (eval/<run>_last_<split>.results.json): "
        "each action is derived from two consecutive poses (`derive_actions` in report.py).", "",
        "Share of each action among all actions (percent)¹:", "", *acts, "",
        "Behaviour: share of turns that undo the previous action (a left right after a right, a right right "
        "after a left); actions per episode; share of episodes that stop within their first two actions; SR, "
        "and SR with the instructions shuffled across episodes (`rpa.py eval --shuffle-instructions`), which "
        "falls towards a language-blind agent's if the policy reads the instruction:", "", *beh, "",
        "¹ An unchanged pose is read as stop when it is the episode's last, else as no-op. Only a camera up "
        "at the top or down at the bottom elevation leaves the pose unchanged (forward is masked where no "
        "location is ahead), so a no-op is such an up or down; the same action as the last of an episode cut "
        "at the step limit reads as stop.", "",
        "## Environment model: next-state MSE against two trivial predictors", "",
        "val_unseen, last validation%s of envmodel/log.jsonl; on the same randomized-teacher transitions, the "
        "MSE of predicting the average next state and of copying the current state. The model should be at "
        "most %g of the better of the two." % (
            iterations([p.get("iteration") for p in res["envmodel"]["per_seed"]]), ENVMODEL_TARGET), "",
        *envmodel_md(res["envmodel"], n), "",
        "## NumPy inference (infer_numpy.py) of the RPA best checkpoint", "", *numpy_md(nc, several), "",
        "## Wall time", "", *wall_md(res["wall"]), "",
        "Per iteration includes the stage's data loading and its periodic validations. A train.sh rerun skips the "
        "stages already done, so its own wall time counts only what it ran.%s" % (
            " With several seeds: the mean over seeds ± the sample standard deviation." if several else ""), "",
        "## Plots", "",
        "- Environment model losses (the paper's Figure 3), `envmodel_loss.png`: %s" % plots["envmodel_loss.png"], "",
        "  ![environment model losses](envmodel_loss.png)", "",
        "- Validation SR over iterations, `val_sr.png`: %s" % plots["val_sr.png"], "",
        "  ![validation SR](val_sr.png)", "",
        "- One val_unseen episode of the RPA model (the paper's Figure 5), `episode.png`%s: %s" % (
            " (seed %s)" % seeds[0] if several else "", plots["episode.png"]),
        *(["  %s: %s (scan %s), NE %.2f m, %s." % (episode["why"], episode["instr_id"], episode["scan"], episode["NE"],
                                                  "success" if episode["SR"] else "failure")] if episode else []),
        "", "  ![episode](episode.png)", ""]
    if several:
        lines += ["## Per seed", "", "Table 1, each seed:", ""] + table_md(res["table1"], {}, seeds) + [""]
        if res["table2"] is not None:
            lines += ["Table 2, each seed:", ""] + table_md(res["table2"], {}, seeds) + [""]
    if res["missing"]:
        lines += ["## Cells without a measurement", ""] + ["- " + m for m in res["missing"]] + [""]
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------------------------
# CLI


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    p = E.ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="run", help="run directories of train.sh, e.g. runs/cpu-geometry-s0; "
                   "several: the seeds of one preset and feature source")
    p.add_argument("--out", help="where results.md, results.json and the plots go (default: the run directory; "
                   "with several, their common name without -sN)")
    p.add_argument("--wall", type=float, help="wall seconds of the train.sh invocation (train.sh passes it)")
    p.add_argument("--commit", help="the commit to name in the report (default: git rev-parse --short HEAD)")
    p.add_argument("--data-dir", help="R2R data for the episode plot (default: $R2R_DATA, else ./data/r2r)")
    p.add_argument("--strict", action="store_true", help="exit 2 when a cell of ours has no measurement")
    args = p.parse_args(argv)
    try:
        runs, out = read_runs(args.runs, args.out)
        res = collect(runs, args.wall, args.commit, "python report.py " + shlex.join(argv))
        os.makedirs(out, exist_ok=True)
        plots = {"envmodel_loss.png": plot_envmodel(runs, os.path.join(out, "envmodel_loss.png")),
                 "val_sr.png": plot_val_sr(runs, os.path.join(out, "val_sr.png"), res["val_max"])}
        plots["episode.png"], episode = plot_episode(runs[0]["run_dir"], os.path.join(out, "episode.png"),
                                                     args.data_dir)
        res["out_dir"], res["plots"], res["episode"] = os.path.abspath(out), plots, episode
        E.write_json(os.path.join(out, "results.json"), res)
        E.atomic_save(os.path.join(out, "results.md"), lambda f: f.write(render(res, plots, episode).encode()))
    except E.DataError as err:
        return E.cli_exit(err)
    status = 0
    if res["numpy_check"]["status"] == "differ":
        print("FAIL: the NumPy inference of the RPA model does not reproduce the PyTorch metrics: %s"
              % json.dumps([one["splits"] for one in res["numpy_check"]["per_seed"]]), file=sys.stderr)
        status = 1
    elif args.strict and res["missing"]:
        print("error: %d cells have no measurement, e.g. %s" % (len(res["missing"]), res["missing"][0]),
              file=sys.stderr)
        status = 2
    print(json.dumps({"results": os.path.join(out, "results.md"), "missing": len(res["missing"]),
                      "numpy": res["numpy_check"]["status"], "plots": plots}))
    return status


if __name__ == "__main__":
    sys.exit(main())

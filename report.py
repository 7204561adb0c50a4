"""The results of train.sh, beside the paper's: results.md, results.json and plots, for one run directory
or for several seeds of one preset and feature source.

    python report.py runs/cpu-geometry-s0 --wall 3600        # one run: writes into the run directory
    python report.py runs/cpu-geometry-s0 --strict           # exit 2 when a cell of ours has no measurement
    python report.py runs/cpu-geometry-s0 runs/cpu-geometry-s1 runs/cpu-geometry-s2 [--out runs/cpu-geometry]

Several run directories must share the preset and the feature source and differ in the seed; they are
written into --out (default: the directories' common name without -sN). Every cell of ours is then the
mean +- the sample standard deviation (ddof=1) over the seeds; results.json and the "Per seed" tables
of results.md hold each seed's value.

Reads only what the pipeline measured: baseline_<agent>_<split>.json, eval/<run>_<best|last>_<split>
.metrics.json, .results.json and .shuffled.metrics.json, <run>/done.json and log.jsonl,
eval/numpy_rpa_best_<split>.metrics.json, and the checkpoints' config. Writes:

    results.md          Table 1 (and Table 2 after ABLATION=1) laid out like the paper's, our rows beside
                        the paper's; diagnostics of the trained policies; the environment model against
                        two trivial predictors; feature source, preset, seeds, commit, machine, wall time
    results.json        the same numbers, each of our cells with the file it was read from
    envmodel_loss.png   the environment model's transition and reward losses (the paper's Figure 3)
    val_sr.png          validation SR over iterations of every policy phase
    episode.png         one val_unseen episode of the RPA model on its scan's graph (the paper's Figure 5)

A missing input makes its cell or plot "not run", never a crash. Exit status: 0; 1 when the NumPy
inference of the RPA model does not reproduce the PyTorch metrics; 2 with --strict when a cell of ours
is empty, or on a usage error (runs of different presets or features, a repeated seed).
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
RUN_NAME = re.compile(r"^(?P<preset>[^-]+)-(?P<features>.+)-s(?P<seed>\d+)$")  # train.sh: <preset>-<features>-s<seed>
RUN_FIELDS = {"features", "data_dir", "seed", "device", "feedback", "reward", "iters", "predictor_residual"}  # set per run by train.sh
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
# Table 1 of Wang et al. (ECCV 2018): Val Seen, Val Unseen and Test (unseen); the paper prints "-" for
# Teacher-forcing on test, left out here.
PAPER_TABLE1 = {
    "Shortest": {"val_seen": dict(TL=10.19, NE=0.00, SR=100, OSR=100),
                 "val_unseen": dict(TL=9.48, NE=0.00, SR=100, OSR=100),
                 "test": dict(TL=9.93, NE=0.00, SR=100, OSR=100)},
    "Random": {"val_seen": dict(TL=9.58, NE=9.45, SR=15.9, OSR=21.4),
               "val_unseen": dict(TL=9.77, NE=9.23, SR=16.3, OSR=22.0),
               "test": dict(TL=9.93, NE=9.77, SR=13.2, OSR=18.3)},
    "Teacher-forcing": {"val_seen": dict(TL=10.95, NE=8.01, SR=27.1, OSR=36.7),
                        "val_unseen": dict(TL=10.67, NE=8.61, SR=19.6, OSR=29.1)},
    "Student-forcing": {"val_seen": dict(TL=11.33, NE=6.01, SR=38.6, OSR=52.9),
                        "val_unseen": dict(TL=8.39, NE=7.81, SR=21.8, OSR=28.4),
                        "test": dict(TL=8.13, NE=7.85, SR=20.4, OSR=26.6)},
    "XE": {"val_seen": dict(TL=11.51, NE=5.79, SR=40.2, OSR=54.1),
           "val_unseen": dict(TL=8.94, NE=7.97, SR=21.3, OSR=28.7),
           "test": dict(TL=9.37, NE=7.82, SR=22.1, OSR=30.1)},
    "Model-free RL": {"val_seen": dict(TL=10.88, NE=5.82, SR=41.9, OSR=53.5),
                      "val_unseen": dict(TL=8.75, NE=7.88, SR=21.5, OSR=28.9),
                      "test": dict(TL=8.83, NE=7.76, SR=23.1, OSR=30.2)},
    "RPA": {"val_seen": dict(TL=8.46, NE=5.56, SR=42.9, OSR=52.6),
            "val_unseen": dict(TL=7.22, NE=7.65, SR=24.6, OSR=31.8),
            "test": dict(TL=9.15, NE=7.53, SR=25.3, OSR=32.5)},
}
# Table 2 of the paper: model-free RL with each reward; it prints NE, SR and OSR (no TL).
PAPER_TABLE2 = {
    "Global Distance": {"val_seen": dict(NE=6.17, SR=35.5, OSR=45.1), "val_unseen": dict(NE=8.20, SR=19.0, OSR=25.6)},
    "Success": {"val_seen": dict(NE=6.21, SR=37.8, OSR=43.2), "val_unseen": dict(NE=8.17, SR=21.3, OSR=26.7)},
    "Discounted": {"val_seen": dict(NE=5.79, SR=40.5, OSR=52.8), "val_unseen": dict(NE=7.74, SR=20.4, OSR=28.5)},
    "Discounted & Success": {"val_seen": dict(NE=5.82, SR=41.9, OSR=53.5),
                             "val_unseen": dict(NE=7.88, SR=21.5, OSR=28.9)},
}


# ----------------------------------------------------------------------------------------------------------
# Reading a run directory


def read_json(path):
    """E.read_json, or None when the file is missing (a malformed file is an error)."""
    return E.read_json(path) if os.path.isfile(path) else None


def read_log(path):
    """The rows of a log.jsonl, [] when there is none. A last line cut short (a run killed while it wrote)
    is left out; a bad line before it is an error."""
    if not os.path.isfile(path):
        return []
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
    """One measured metrics file: {"source": rel, "metrics": {...} or None}."""
    m = read_json(os.path.join(run, rel))
    return {"source": rel, "metrics": m if isinstance(m, dict) else None}


def row_measurements(run, kind, name):
    """Our measurements of one table row: {variant: {split: measurement}}; baselines have one variant, a
    training run its last and best checkpoints, a row of the paper's only none."""
    if kind == "baseline":
        return {"measured": {s: measurement(run, "baseline_%s_%s.json" % (name, s)) for s in SPLITS}}
    if kind == "run":
        return {w: {s: measurement(run, "eval/%s_%s_%s.metrics.json" % (name, w, s)) for s in SPLITS}
                for w in ("last", "best")}
    return {}


def checkpoint_info(run):
    """Config, phase and iteration of every checkpoint there is: {"rpa/best.pt": {...}}. torch is imported
    here only, so that the rest of the report runs where it is missing."""
    paths = sorted(glob.glob(os.path.join(run, "*", "best.pt")) + glob.glob(os.path.join(run, "*", "last.pt")))
    if not paths:
        return {}
    import torch

    info = {}
    for p in paths:
        try:
            ckpt = torch.load(p, map_location="cpu", weights_only=True)
            info[os.path.relpath(p, run)] = {"config": ckpt["config"], "phase": ckpt["phase"],
                                             "iteration": ckpt["iteration"], "state": ckpt.get("state", {})}
        except Exception as err:  # a half-written checkpoint of a killed run: say so, report the rest
            info[os.path.relpath(p, run)] = {"error": str(err).splitlines()[0][:160]}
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
    try:
        head = subprocess.run(["git", "-C", root, "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", root, "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
        return head + (" (with uncommitted changes)" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"


def machine():
    cpu = platform.processor() or platform.machine()
    if os.path.isfile("/proc/cpuinfo"):
        with open("/proc/cpuinfo") as f:
            names = [line.split(":", 1)[1].strip() for line in f if line.startswith("model name")]
        cpu = names[0] if names else cpu
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    gpu = "none"
    try:
        import torch

        if torch.cuda.is_available():
            gpu = torch.cuda.get_device_name(0)
    except ImportError:
        pass
    return {"platform": platform.platform(), "cpu": cpu, "cores": cores, "gpu": gpu,
            "python": platform.python_version()}


def stage_times(run):
    """Wall seconds (done.json, summed over resumes) and iterations (log.jsonl) of each training stage."""
    out = {}
    for name in STAGES:
        done = read_json(os.path.join(run, name, "done.json"))
        log = read_log(os.path.join(run, name, "log.jsonl"))
        if done is None and not log:
            continue
        out[name] = {"seconds": done.get("seconds") if done else None, "iterations": log[-1]["iteration"] if log else 0,
                     "done": done is not None}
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
    res = {"status": "not run", "splits": {}}
    found = False
    for s in SPLITS:
        np_m = read_json(os.path.join(run, "eval", "numpy_rpa_best_%s.metrics.json" % s))
        pt_m = read_json(os.path.join(run, "eval", "rpa_best_%s.metrics.json" % s))
        if np_m is None:
            res["splits"][s] = "not run"
            continue
        found = True
        if pt_m is None:
            res["splits"][s] = "no PyTorch metrics to compare with"
            continue
        diff = {k: (pt_m.get(k), np_m.get(k)) for k in sorted(set(pt_m) | set(np_m))
                if not (isinstance(pt_m.get(k), (int, float)) and isinstance(np_m.get(k), (int, float))
                        and abs(pt_m[k] - np_m[k]) <= NUMPY_TOL)}
        traj = compare_trajectories(os.path.join(run, "eval", "rpa_best_%s.results.json" % s),
                                    os.path.join(run, "eval", "numpy_rpa_best_%s.results.json" % s))
        res["splits"][s] = {"differ": diff, "trajectories": traj}
    if found:
        ok = all(isinstance(v, dict) and not v["differ"] and not v["trajectories"].startswith("differ")
                 for v in res["splits"].values())
        res["status"] = "equal" if ok else "differ"
    return res


def compare_trajectories(pt_path, np_path):
    pt, nq = read_json(pt_path), read_json(np_path)
    if pt is None or nq is None:
        return "not compared (a results file is missing)"
    key = lambda r: r["instr_id"]  # noqa: E731
    pt, nq = sorted(pt, key=key), sorted(nq, key=key)
    if [r["instr_id"] for r in pt] != [r["instr_id"] for r in nq]:
        return "differ: not the same instruction ids"
    for a, b in zip(pt, nq):
        if len(a["trajectory"]) != len(b["trajectory"]) or any(
                p[0] != q[0] or abs(p[1] - q[1]) > NUMPY_TOL or abs(p[2] - q[2]) > NUMPY_TOL
                for p, q in zip(a["trajectory"], b["trajectory"])):
            return "differ: first at %s" % a["instr_id"]
    return "identical (%d episodes)" % len(pt)


def episode_counts(run):
    """Instructions per split, from the first results file of the split that there is."""
    counts = {}
    for s in SPLITS:
        files = sorted(glob.glob(os.path.join(run, "eval", "*_%s.results.json" % s)))
        if files:
            counts[s] = len(read_json(files[0]))
    return counts


# ----------------------------------------------------------------------------------------------------------
# Diagnostics of a trained policy, from its trajectories


NO_OP = "no-op"  # a pose that does not change in mid-episode: camera up at the top or down at the bottom
ACTION_KINDS = E.ACTIONS + (NO_OP,)


def derive_actions(trajectory, tol=1e-6):
    """The actions of one episode of the official results format, read from its poses.

    trajectory: [[viewpoint_id, heading, elevation], ...], the start pose first, then one pose after every
    action, turns and the final stop included (E.R2RBatch.trajectories). Between consecutive poses:
    another viewpoint is forward; heading +30 degrees (mod 360) is right, -30 degrees left; elevation +30
    degrees up, -30 degrees down; the same pose is stop when it is the last, else NO_OP. Only a camera
    up at the top or down at the bottom elevation leaves the pose unchanged (forward is masked where no
    location is ahead), so an unchanged pose in mid-episode cannot be stop, since the episode went on;
    as the last pose of an episode cut at max_steps it still reads as stop. Any other change is not one
    action: E.DataError. Returns a list of names of E.ACTIONS (and NO_OP).
    """
    step = E.HEADING_STEP
    actions = []
    for k, (p, q) in enumerate(zip(trajectory[:-1], trajectory[1:])):
        dh = float(E.wrap(q[1] - p[1]))
        de = q[2] - p[2]
        if q[0] != p[0]:
            actions.append("forward")
        elif abs(de) <= tol and abs(dh - step) <= tol:
            actions.append("right")
        elif abs(de) <= tol and abs(dh + step) <= tol:
            actions.append("left")
        elif abs(dh) <= tol and abs(de - step) <= tol:
            actions.append("up")
        elif abs(dh) <= tol and abs(de + step) <= tol:
            actions.append("down")
        elif abs(dh) <= tol and abs(de) <= tol:
            actions.append("stop" if k + 2 == len(trajectory) else NO_OP)
        else:
            raise E.DataError("poses %d and %d (%r -> %r) are not one action" % (k, k + 1, p, q))
    return actions


UNDO = {"left": "right", "right": "left"}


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


def diagnostics(run, name, split):
    """Diagnostics of the last checkpoint of one run on one split, or None when its results file is missing."""
    rel = "eval/%s_last_%s.results.json" % (name, split)
    results = read_json(os.path.join(run, rel))
    if results is None:
        return None
    try:
        episodes = [derive_actions(r["trajectory"]) for r in results]
    except E.DataError as err:
        raise E.DataError("%s: %s" % (os.path.join(run, rel), err)) from None
    d = action_stats(episodes)
    d["source"] = rel
    m = read_json(os.path.join(run, "eval", "%s_last_%s.metrics.json" % (name, split))) or {}
    sh = read_json(os.path.join(run, "eval", "%s_last_%s.shuffled.metrics.json" % (name, split))) or {}
    d["values"]["SR"], d["values"]["SR_shuffled"] = m.get("SR"), sh.get("SR")
    return d


# ----------------------------------------------------------------------------------------------------------
# The environment model against two trivial predictors of the next state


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

    per_action = v.get("per_action") or {}
    out = {"iteration": rows[-1]["iteration"], "overall": entry(v["l_transition"], v.get("mean_state"),
                                                                 v.get("copy_state"))}
    for a in E.ACTIONS:
        if a in per_action:
            p = per_action[a]
            out[a] = entry(p.get("model"), p.get("mean_state"), p.get("copy_state"), p.get("n"))
    return out


# ----------------------------------------------------------------------------------------------------------
# One run directory, then several seeds of it


def run_name(run):
    """(preset, features, seed) from a directory named <preset>-<features>-s<seed>, else Nones."""
    m = RUN_NAME.match(os.path.basename(os.path.abspath(run)))
    return (m.group("preset"), m.group("features"), int(m.group("seed"))) if m else (None, None, None)


def collect_run(run):
    """What one run directory measured, and who it is: preset, features and seed from its checkpoints,
    else from its name."""
    ckpts = checkpoint_info(run)
    configs = [c["config"] for c in ckpts.values() if "config" in c]
    main = ckpts.get("rpa/best.pt", {}).get("config") or (configs[0] if configs else {})
    name_preset, name_features, name_seed = run_name(run)
    seeds = sorted({c["seed"] for c in configs})
    tables = {t: {label: row_measurements(run, kind, name) for label, kind, name, _ in rows}
              for t, rows in (("table1", TABLE1), ("table2", TABLE2))}
    return {
        "run_dir": os.path.abspath(run),
        "preset": preset_of(main) if main else name_preset or "unknown (no checkpoint)",
        "features": main.get("features") or name_features,
        "seeds_in_checkpoints": seeds,
        "seed": seeds[0] if len(seeds) == 1 else (name_seed if not seeds else None),
        "val_max": main.get("val_max"),
        "config": main,
        "ablation": any(os.path.isdir(os.path.join(run, n)) for n in ABLATION_RUNS),
        "checkpoints": {n: {"best_iteration": ckpts.get(n + "/best.pt", {}).get("iteration"),
                            "last_iteration": ckpts.get(n + "/last.pt", {}).get("iteration")} for n in POLICY_RUNS},
        "tables": tables,
        "stages": stage_times(run),
        "evaluation_seconds": eval_seconds(run),
        "episodes": episode_counts(run),
        "numpy_check": numpy_check(run),
        "diagnostics": {n: {s: diagnostics(run, n, s) for s in SPLITS} for n in TRAINED_RUNS},
        "envmodel": envmodel_check(run),
    }


def summarize(values):
    """{"mean", "std", "n"} of the numbers among values (None where a seed has none): the sample standard
    deviation (ddof=1), None below two numbers."""
    v = [float(x) for x in values if isinstance(x, (int, float)) and not isinstance(x, bool)]
    return {"mean": float(np.mean(v)) if v else None, "std": float(np.std(v, ddof=1)) if len(v) >= 2 else None,
            "n": len(v)}


def combine_cells(per_seed):
    """One cell of ours over seeds. per_seed: [(seed, measurement)]. metrics: the file's own dict with one
    seed, else the mean of each metric over the seeds that have it; std and n per metric."""
    ms = [m["metrics"] for _, m in per_seed]
    have = [m for m in ms if m is not None]
    keys = sorted({k for m in have for k in m})
    stats = {k: summarize([m.get(k) if m else None for m in ms]) for k in keys}
    if len(ms) == 1:
        metrics = ms[0]
    else:
        metrics = {k: s["mean"] for k, s in stats.items()} if have else None
    return {"source": per_seed[0][1]["source"], "metrics": metrics, "std": {k: s["std"] for k, s in stats.items()},
            "n": {k: s["n"] for k, s in stats.items()},
            "per_seed": [{"seed": seed, "metrics": m["metrics"]} for seed, m in per_seed]}


def paper_cells(row, paper):
    """The paper's row in our units (fractions for SR-like metrics), so results.json compares like with like."""
    printed = paper.get(row, {}) if row else {}
    return {s: {k: (v / 100.0 if k in PERCENT else v) for k, v in printed.get(s, {}).items()}
            for s in PAPER_SPLITS}, printed


def build_table(runs, rows, paper, key):
    table = []
    for label, kind, name, prow in rows:
        if name in OPTIONAL_RUNS and not any(os.path.isdir(os.path.join(r["run_dir"], name)) for r in runs):
            continue
        variants = runs[0]["tables"][key][label]
        ours = {w: {s: combine_cells([(r["seed"], r["tables"][key][label][w][s]) for r in runs]) for s in SPLITS}
                for w in variants}
        cells, printed = paper_cells(prow, paper)
        table.append({"row": label, "name": name, "kind": kind, "paper_row": prow, "ours": ours, "paper": cells,
                      "paper_printed": printed})
    return table


def combine_diagnostics(runs):
    out = {}
    for name in TRAINED_RUNS:
        out[name] = {}
        for s in SPLITS:
            per = [r["diagnostics"][name][s] for r in runs]
            keys = sorted({k for d in per if d for k in d["values"]})
            out[name][s] = {"source": "eval/%s_last_%s.results.json" % (name, s),
                            "summary": {k: summarize([d["values"].get(k) if d else None for d in per]) for k in keys},
                            "per_seed": [dict(d, seed=r["seed"]) if d else {"seed": r["seed"], "status": "not run"}
                                         for r, d in zip(runs, per)]}
    return out


def combine_envmodel(runs):
    per = [r["envmodel"] for r in runs]
    rows = [k for k in ("overall",) + E.ACTIONS if any(p and k in p for p in per)]
    summary = {k: {c: summarize([p[k][c] if p and k in p else None for p in per])
                   for c in ("model", "mean_state", "copy_state", "ratio", "n")} for k in rows}
    return {"split": "val_unseen", "target_ratio": ENVMODEL_TARGET, "summary": summary,
            "per_seed": [dict(p, seed=r["seed"]) if p else {"seed": r["seed"], "status": "not run"}
                         for r, p in zip(runs, per)]}


def combine_stages(runs):
    out = {}
    for name in STAGES:
        per = [(r["seed"], r["stages"].get(name)) for r in runs]
        if all(st is None for _, st in per):
            continue
        secs = summarize([st["seconds"] if st else None for _, st in per])
        its = summarize([st["iterations"] if st else None for _, st in per])
        out[name] = {"seconds": secs["mean"], "seconds_std": secs["std"], "iterations": its["mean"],
                     "done": all(st and st["done"] for _, st in per),
                     "per_seed": [dict(st, seed=seed) if st else {"seed": seed, "status": "not run"}
                                  for seed, st in per]}
    return out


def combine_numpy(runs):
    per = [dict(r["numpy_check"], seed=r["seed"]) for r in runs]
    status = [p["status"] for p in per]
    if "differ" in status:
        overall = "differ"
    elif all(s == "equal" for s in status):
        overall = "equal"
    elif all(s == "not run" for s in status):
        overall = "not run"
    else:
        overall = "not run for seed %s" % ", ".join(str(p["seed"]) for p in per if p["status"] != "equal")
    return {"status": overall, "tolerance": NUMPY_TOL, "per_seed": per}


def missing_cells(results):
    """Every cell of ours (table, row, variant, split, metric, and the seed with several) that no
    measurement file fills."""
    several = len(results["seeds_of_runs"]) > 1
    missing = []
    for title, table in (("Table 1", results["table1"]), ("Table 2", results["table2"])):
        for row in table or []:
            for variant, splits in row["ours"].items():
                for split, cell in splits.items():
                    for one in cell["per_seed"]:
                        m = one["metrics"]
                        for col in COLUMNS:
                            if m is None or not isinstance(m.get(col), (int, float)):
                                missing.append("%s | %s | %s | %s | %s" % (title, row["row"], variant, split, col)
                                               + (" | seed %s" % one["seed"] if several else ""))
    if results["numpy_check"]["status"] != "equal":
        missing.append("NumPy check | %s" % results["numpy_check"]["status"])
    return missing


def check_same_experiment(runs):
    """Several run directories are the seeds of one experiment: the same preset and features, each its
    own seed. Returns an error line, or None."""
    for r in runs:
        if r["seed"] is None:
            return "cannot tell the seed of %s (checkpoints: %s; name not <preset>-<features>-s<seed>)" % (
                r["run_dir"], r["seeds_in_checkpoints"] or "none")
    for key in ("preset", "features"):
        if len({r[key] for r in runs}) > 1:
            return "the runs differ in %s: %s" % (key, ", ".join("%s %s" % (r["run_dir"], r[key]) for r in runs))
    configs = [r["config"] for r in runs if r["config"]]
    differ = sorted({k for c in configs for k in set(c) | set(configs[0])
                     if k not in RUN_FIELDS and c.get(k) != configs[0].get(k)})
    if differ:
        return "the runs' checkpoints differ in %s" % ", ".join(differ)
    seeds = [r["seed"] for r in runs]
    if len(set(seeds)) < len(seeds):
        return "seed %s repeats: %s" % (next(s for s in seeds if seeds.count(s) > 1), ", ".join(
            "%s seed %s" % (r["run_dir"], r["seed"]) for r in runs))
    return None


def default_out(dirs):
    """The common name of run directories <name>-s<seed> without -s<seed>, or None."""
    stems = {re.sub(r"-s\d+$", "", os.path.normpath(d)) for d in dirs}
    return stems.pop() if len(stems) == 1 and all(re.search(r"-s\d+$", os.path.normpath(d)) for d in dirs) else None


def collect(runs, wall=None, commit=None, report_command=None):
    """Everything the report says, as one JSON-able dict (results.json), over the collect_run of one or more
    run directories (the seeds of one experiment: check_same_experiment)."""
    runs = sorted(runs, key=lambda r: (r["seed"] is None, r["seed"] or 0))
    first = runs[0]
    ablation = any(r["ablation"] for r in runs)
    seeds = [r["seed"] for r in runs]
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
        "diagnostics": combine_diagnostics(runs),
        "envmodel": combine_envmodel(runs),
        "numpy_check": combine_numpy(runs),
    }
    results["missing"] = missing_cells(results)
    return results


# ----------------------------------------------------------------------------------------------------------
# Plots (matplotlib, Agg: no display needed)


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def not_run_png(path, title, reason):
    """A placeholder figure, so that results.md never links to a file that is not there."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 2.5))
    ax.axis("off")
    ax.text(0.5, 0.5, "%s\nnot run: %s" % (title, reason), ha="center", va="center", wrap=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return "not run: " + reason


def plot_envmodel(runs, path):
    """The paper's Figure 3: l_transition and l_reward over iterations, train per iteration, val points; beside
    the val l_transition, dashed and dotted, the MSE of the mean next state and of a copy of the current
    state on the same transitions (logs that lack them draw without)."""
    logs = [(r["seed"], read_log(os.path.join(r["run_dir"], "envmodel", "log.jsonl"))) for r in runs]
    logs = [(seed, rows) for seed, rows in logs if rows]
    if not logs:
        return not_run_png(path, "environment model losses", "no envmodel/log.jsonl")
    several = len(logs) > 1
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, key, title in zip(axes, ("l_transition", "l_reward"), ("transition loss (next-state MSE)", "reward loss")):
        for j, (seed, rows) in enumerate(logs):
            alpha = 1.0 if j == 0 else 0.5
            ax.plot([r["iteration"] for r in rows], [r[key] for r in rows], color="0.6", lw=0.8, alpha=alpha,
                    label="train (per iteration)" if j == 0 else None)
            for k, (split, style) in enumerate(zip(SPLITS, ("o-", "s-"))):
                val = [(r["iteration"], r["val"][split]) for r in rows if split in r.get("val", {})]
                if not val:
                    continue
                lab = lambda what: what if j == 0 else None  # noqa: E731
                ax.plot([i for i, _ in val], [v[key] for _, v in val], style, ms=4, color="C%d" % k, alpha=alpha,
                        label=lab("%s, model" % split if key == "l_transition" else split))
                if key != "l_transition":
                    continue
                for base, ls in (("mean_state", "--"), ("copy_state", ":")):
                    pts = [(i, v[base]) for i, v in val if v.get(base) is not None]
                    if pts:
                        ax.plot(*zip(*pts), ls, lw=1.5, color="C%d" % k, alpha=alpha,
                                label=lab("%s, %s" % (split, base.replace("_", " "))))
        ax.set_xlabel("iteration")
        ax.set_ylabel(key)
        ax.set_title(title)
        ax.legend(fontsize=7)
    fig.suptitle("Environment model learning (MSE on the randomized teacher's transitions; dashed: mean next "
                 "state, dotted: copy of the current state%s)" % ("; one set of lines per seed" if several else ""),
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return "ok"


def best_iteration(rows):
    """The iteration best.pt holds: the first validation with the highest val_unseen SR, as
    rpa.train_policy keeps it (a strictly higher SR replaces it, so ties keep the earliest)."""
    best, at = -1.0, None
    for r in rows:
        if "val" in r:
            sr = r["val"].get("val_unseen", next(iter(r["val"].values())))["SR"]
            if sr > best:
                best, at = sr, r["iteration"]
    return at


def plot_val_sr(runs, path, val_max):
    several = len(runs) > 1
    logs = [(name, r["seed"], [x for x in read_log(os.path.join(r["run_dir"], name, "log.jsonl")) if "val" in x])
            for name in POLICY_RUNS for r in runs]
    logs = [x for x in logs if x[2]]
    if not logs:
        return not_run_png(path, "validation SR", "no policy phase has logged a validation")
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    color = {name: "C%d" % k for k, name in enumerate(dict.fromkeys(n for n, _, _ in logs))}
    for ax, split in zip(axes, SPLITS):
        seen = set()
        for name, seed, rows in logs:
            pts = [(r["iteration"], 100 * r["val"][split]["SR"]) for r in rows if split in r["val"]]
            if not pts:
                continue
            ax.plot(*zip(*pts), "o-", ms=3, lw=1 if several else 1.5, color=color[name],
                    label=None if name in seen else name)
            seen.add(name)
            b = best_iteration(rows)
            if b in dict(pts):
                ax.plot([b], [dict(pts)[b]], "*", ms=12, color=color[name])
        ax.set_title(split)
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("SR (%)")
    axes[1].legend(title="phase (star: best.pt)", fontsize=8)
    sub = "the first %d instructions of each split" % val_max if val_max else "all instructions"
    fig.suptitle("Validation success rate during training (%s%s)" % (
        sub, "; one line per seed" if several else ""))
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return "ok"


def pick_episode(results, tasks, data_dir):
    """The first episode of the results file that succeeds (NE < 3 m), else the first: (result, task, k,
    metrics, graph) where graph = (ids, pos, adj)."""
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
            pred = [index[p[0]] for p in r["trajectory"]]
            ref = [index[v] for v in t["path"]]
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
    except E.DataError as err:
        return not_run_png(path, "RPA episode", str(err)), None
    picked, why = pick_episode(results, tasks, data_dir)
    if picked is None:
        return not_run_png(path, "RPA episode", "no episode of the results file is in the val_unseen tasks"), None
    r, t, k, m, (ids, pos, adj) = picked
    index = {v: i for i, v in enumerate(ids)}
    agent = [index[p[0]] for p in r["trajectory"]]
    agent = [a for j, a in enumerate(agent) if j == 0 or a != agent[j - 1]]  # turns in place drawn once
    ref = [index[v] for v in t["path"]]
    plt = _plt()
    from matplotlib.collections import LineCollection

    xy = pos[:, :2]  # top-down: pose[3], pose[7]
    w, h = np.ptp(xy, 0) + 1.0
    fig, ax = plt.subplots(figsize=(9, float(np.clip(9 * h / w, 4, 11)) + 1.2))
    i, j = np.nonzero(np.triu(adj))
    ax.add_collection(LineCollection(np.stack([xy[i], xy[j]], 1), colors="0.85", linewidths=0.8, zorder=1))
    ax.scatter(xy[:, 0], xy[:, 1], s=8, color="0.75", zorder=2, label="viewpoints")
    ax.plot(xy[ref, 0], xy[ref, 1], "o-", color="C0", lw=3, ms=6, zorder=3, label="annotated path")
    ax.plot(xy[agent, 0], xy[agent, 1], "o--", color="C1", lw=2, ms=4, zorder=4, label="agent (RPA, best)")
    ax.plot(*xy[ref[0]], "s", color="green", ms=13, zorder=5, label="start")
    ax.plot(*xy[ref[-1]], "*", color="red", ms=18, zorder=5, label="goal")
    ax.plot(*xy[agent[-1]], "X", color="C1", ms=12, zorder=6, label="agent stops")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="best", fontsize=8)
    instr = t["instructions"][k]
    ax.set_title("%s\n%s, scan %s: NE %.2f m, %s" % (textwrap.fill(instr, 90), r["instr_id"], t["scan"], m["NE"],
                                                     "success" if m["SR"] else "failure"), fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return "ok", {"instr_id": r["instr_id"], "scan": t["scan"], "instruction": instr, "why": why,
                  "NE": m["NE"], "SR": m["SR"]}


# ----------------------------------------------------------------------------------------------------------
# results.md


def fmt(v, col, printed=False):
    """TL, NE: metres, two decimals. SR-like: percent, one decimal. The paper's (printed) in its own units."""
    if v is None:
        return "–"
    if printed:
        return "%.2f" % v if col in ("TL", "NE") else "%.1f" % v
    return "%.1f" % (100 * v) if col in PERCENT else "%.2f" % v


def fmt_stat(mean, std, f, n=None, of=None):
    """mean, or mean ± std with several seeds, each by the formatter f; (n of N seeds) where some lack it."""
    if mean is None:
        return "–"
    text = f(mean) + (" ± " + f(std) if std is not None else "")
    return text + (" (%d of %d seeds)" % (n, of) if n is not None and of and n < of else "")


def fmt_cell(cell, col):
    if cell["metrics"] is None:
        return "not run"
    return fmt_stat(cell["metrics"].get(col), cell["std"].get(col), lambda v: fmt(v, col), cell["n"].get(col),
                    len(cell["per_seed"]))


def iterations(its):
    its = [i for i in dict.fromkeys(its) if i]
    return " (iteration%s %s)" % ("s" if len(its) > 1 else "", ", ".join(map(str, its))) if its else ""


def header(cols):
    return ["| model | row | " + " | ".join("%s %s" % (s.replace("val_", ""), c) for s in SPLITS for c in cols) + " |",
            "|---|---|" + "---:|" * (len(SPLITS) * len(cols))]


def table_md(table, checkpoints):
    lines = header(COLUMNS)
    for row in table:
        printed = row["paper_printed"]
        lines.append("| %s | paper | %s |" % (row["row"], " | ".join(
            fmt(printed.get(s, {}).get(c), c, True) for s in SPLITS for c in COLUMNS)))
        for variant, splits in row["ours"].items():
            label = "ours"
            if variant != "measured":
                label = "ours, %s%s" % (variant, iterations(checkpoints.get(row["name"], {}).get(
                    "%s_iteration" % variant, [])))
            cells = [fmt_cell(splits[s], c) for s in SPLITS for c in COLUMNS]
            lines.append("| %s | %s | %s |" % (row["row"], label, " | ".join(cells)))
    return "\n".join(lines)


def paper_test_md():
    lines = ["| model | test TL | test NE | test SR | test OSR |", "|---|---:|---:|---:|---:|"]
    for label in PAPER_TABLE1:
        t = PAPER_TABLE1[label].get("test", {})
        lines.append("| %s | %s |" % (label, " | ".join(fmt(t.get(c), c, True) for c in PAPER_COLUMNS)))
    return "\n".join(lines)


def per_seed_md(table, seeds):
    lines = header(COLUMNS)
    for row in table:
        for variant, splits in row["ours"].items():
            if all(one["metrics"] is None for s in SPLITS for one in splits[s]["per_seed"]):
                continue
            for k, seed in enumerate(seeds):
                cells = []
                for s in SPLITS:
                    m = splits[s]["per_seed"][k]["metrics"]
                    cells += ["not run" if m is None else fmt(m.get(c), c) for c in COLUMNS]
                lines.append("| %s | seed %s, %s | %s |" % (row["row"], seed, variant, " | ".join(cells)))
    return "\n".join(lines)


PCT = lambda v: "%.1f" % (100 * v)  # noqa: E731
F2 = lambda v: "%.2f" % v  # noqa: E731
F1 = lambda v: "%.1f" % v  # noqa: E731
F4 = lambda v: "%.4f" % v  # noqa: E731


def diagnostics_md(diag, n_seeds):
    def stat(summary, key, f):
        s = summary.get(key)
        return fmt_stat(s["mean"], s["std"], f, s["n"], n_seeds) if s else "–"

    acts = ["| model | split | " + " | ".join(ACTION_KINDS) + " |", "|---|---|" + "---:|" * len(ACTION_KINDS)]
    beh = ["| model | split | turns undoing the previous action | mean length | median | p10 | p90 | stops within "
           "2 actions | SR | SR, instructions shuffled |", "|---|---|" + "---:|" * 8]
    for name in TRAINED_RUNS:
        for s in SPLITS:
            d = diag[name][s]
            sm = d["summary"]
            if not sm:
                acts.append("| %s | %s | %s |" % (name, s, " | ".join(["not run"] * len(ACTION_KINDS))))
                beh.append("| %s | %s | %s |" % (name, s, " | ".join(["not run"] * 8)))
                continue
            acts.append("| %s | %s | %s |" % (name, s, " | ".join(stat(sm, "share_" + a, PCT) for a in ACTION_KINDS)))
            shuffled = stat(sm, "SR_shuffled", PCT) if sm.get("SR_shuffled", {}).get("n") else "not run"
            beh.append("| %s | %s | %s |" % (name, s, " | ".join(
                [stat(sm, "turn_undo_share", PCT), stat(sm, "length_mean", F2), stat(sm, "length_median", F1),
                 stat(sm, "length_p10", F1), stat(sm, "length_p90", F1), stat(sm, "stop_within_2", PCT),
                 stat(sm, "SR", PCT), shuffled])))
    return acts, beh


def envmodel_md(env, n_seeds):
    sm = env["summary"]
    if not sm:
        return ["not run (no validation in envmodel/log.jsonl)."]
    if sm["overall"]["mean_state"]["n"] == 0:
        note = ["The log has no trivial predictors' MSE (written by an older rpa.py); the model's alone:", ""]
    else:
        note = []

    def stat(row, col, f):
        s = sm[row][col]
        return fmt_stat(s["mean"], s["std"], f, s["n"], n_seeds)

    lines = note + ["| transitions | model | mean next state | copy of current state | model / min(baselines) | "
                    "target <= %g | n |" % ENVMODEL_TARGET, "|---|---:|---:|---:|---:|---|---:|"]
    for row in sm:
        r = sm[row]["ratio"]["mean"]
        exact = sm[row]["ratio"]["n"] == 0 and sm[row]["mean_state"]["n"] and sm[row]["copy_state"]["n"]
        lines.append("| %s | %s | %s | %s | %s | %s | %s |" % (
            "all" if row == "overall" else row, stat(row, "model", F4), stat(row, "mean_state", F4),
            stat(row, "copy_state", F4), "– (a baseline is exact)" if exact else stat(row, "ratio", F2),
            "–" if r is None else ("met" if r <= ENVMODEL_TARGET else "not met"),
            "–" if sm[row]["n"]["mean"] is None else "%d" % round(sm[row]["n"]["mean"])))
    return lines


def duration(s):
    if s is None:
        return "not measured"
    return "%d s (%dh%02dm)" % (s, s // 3600, s % 3600 // 60) if s >= 60 else "%d s" % s


def numpy_md(nc, several):
    lines = []
    if nc["status"] == "equal":
        lines.append("NumPy metrics equal PyTorch (every metric within %g on %s)." % (NUMPY_TOL, " and ".join(SPLITS)))
    elif nc["status"] == "differ":
        lines.append("**FAIL: NumPy metrics differ from PyTorch.**")
    else:
        lines.append("not run (no eval/numpy_rpa_best_*.metrics.json)." if nc["status"] == "not run" else nc["status"])
    for one in nc["per_seed"]:
        for s, v in one["splits"].items():
            where = "%s%s" % (s, ", seed %s" % one["seed"] if several else "")
            if isinstance(v, dict):
                lines.append("- %s: %s; trajectories %s" % (
                    where, "all metrics equal" if not v["differ"] else "differ: " + ", ".join(
                        "%s PyTorch %r NumPy %r" % (k, a, b) for k, (a, b) in v["differ"].items()), v["trajectories"]))
            else:
                lines.append("- %s: %s" % (where, v))
    return lines


def render(res, plots, episode):
    w = res["wall"]
    nc = res["numpy_check"]
    seeds = res["seeds_of_runs"]
    n = len(seeds)
    several = n > 1
    title = "%s preset, %s features, seed%s %s" % (res["preset"], res["features"] or "unknown",
                                                  "s" if len(res["seeds"]) > 1 else "",
                                                  ", ".join(map(str, res["seeds"])) or "unknown")
    vm = res["val_max"]  # None: no checkpoint to read it from
    validations = (" (on the first %d instructions of each split)" % vm if vm
                   else " (on all instructions)" if vm == 0 else "")
    lines = ["# Results: %s" % title, ""]
    if nc["status"] == "differ":
        lines += ["**FAIL: the NumPy inference of the RPA model does not reproduce the PyTorch metrics** "
                  "(see the NumPy check below).", ""]
    lines += [
        "- **Features:** %s" % res["feature_note"],
        "- **Preset:** %s; **seed%s:** %s; **commit:** %s" % (
            res["preset"], "s" if len(res["seeds"]) > 1 else "", ", ".join(map(str, res["seeds"])) or "unknown",
            res["commit"]),
        "- **Command:** `%s`; this report: `%s`" % (res["command"]["train"], res["command"]["report"]),
        "- **Run directories:** %s" % ", ".join("`%s`" % d for d in res["run_dirs"]),
        "- **Machine** (that ran this report): %s; %s, %s cores; GPU: %s; Python %s" % (
            res["machine"]["platform"], res["machine"]["cpu"], res["machine"]["cores"], res["machine"]["gpu"],
            res["machine"]["python"]),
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
    lines += [
        "- TL and NE in metres, SR, OSR, SPL and nDTW in percent; \"–\": no number (the paper gives none, or has "
        "no such row); \"not run\": no measurement file.",
        "",
        "## Table 1: comparison with the baselines (the paper's Table 1)",
        "",
        table_md(res["table1"], res["checkpoints"]),
        "",
        "The paper's rows are from Table 1 of the paper. Its Teacher-forcing and Student-forcing rows are the "
        "models of Anderson et al. (CVPR 2018); our Teacher-forcing row is our policy trained with cross-entropy "
        "and teacher forcing, and our XE is trained with student forcing (actions sampled from the policy), the "
        "paper's XE. Model-free RL, continued is the model-free policy trained on from Model-free RL's last "
        "checkpoint for as many iterations as RPA is, the comparison that gives both the same training; the "
        "paper has no such row. Stop is the agent that stops at once; the paper has no such row.",
        "",
        "The paper's test (unseen) split, for reference (Table 1 of the paper; no score of ours):",
        "",
        paper_test_md(),
        "",
        "## Table 2: reward shaping (the paper's Table 2)",
        "",
    ]
    if res["table2"] is None:
        lines += ["not run (train with `ABLATION=1 bash train.sh`: model-free RL with each of the four rewards)."]
    else:
        lines += [table_md(res["table2"], res["checkpoints"]), "",
                  "The paper's rows are from Table 2 of the paper, which gives NE, SR and OSR only. Discounted & "
                  "Success is the Model-free RL row of Table 1 (the same run)."]
    acts, beh = diagnostics_md(res["diagnostics"], n)
    lines += ["", "## Diagnostics of the trained policies", "",
              "The last checkpoint of each run, read from its trajectories (eval/<run>_last_<split>.results.json): "
              "each action is derived from two consecutive poses (`derive_actions` in report.py).", "",
              "Share of each action among all actions (percent)¹:", ""] + acts + [
              "", "Behaviour: share of turns that undo the previous action (a left right after a right, a right right "
              "after a left); actions per episode; share of episodes that stop within their first two actions; SR, "
              "and SR with the instructions shuffled across episodes (`rpa.py eval --shuffle-instructions`), which "
              "falls towards a language-blind agent's if the policy reads the instruction:", ""] + beh + [
              "", "¹ An unchanged pose is read as stop when it is the episode's last, else as no-op. Only a camera up "
              "at the top or down at the bottom elevation leaves the pose unchanged (forward is masked where no "
              "location is ahead), so a no-op is such an up or down; the same action as the last of an episode cut "
              "at the step limit reads as stop.", ""]
    lines += ["## Environment model: next-state MSE against two trivial predictors", "",
              "val_unseen, last validation%s of envmodel/log.jsonl; on the same randomized-teacher transitions, the "
              "MSE of predicting the average next state and of copying the current state. The model should be at "
              "most %g of the better of the two." % (
                  iterations([p.get("iteration") for p in res["envmodel"]["per_seed"]]), ENVMODEL_TARGET), ""]
    lines += envmodel_md(res["envmodel"], n)
    lines += ["", "## NumPy inference (infer_numpy.py) of the RPA best checkpoint", ""] + numpy_md(nc, several)
    lines += ["", "## Wall time", "", "| stage | iterations | wall | per iteration |", "|---|---:|---:|---:|"]
    total = 0
    for name, st in w["stages"].items():
        sec = st["seconds"]
        total += sec or 0
        per = "%.2f s" % (sec / st["iterations"]) if sec and st["iterations"] else "–"
        wall = duration(sec) + (" ± %d s" % st["seconds_std"] if st["seconds_std"] is not None else "")
        its = "%d" % st["iterations"] if st["iterations"] is not None else "–"
        lines.append("| %s | %s | %s | %s |" % (name + ("" if st["done"] else " (not finished)"), its, wall, per))
    ev = w["evaluation_seconds"]
    lines += [
        "| training stages, sum | | %s | |" % duration(total),
        "| greedy evaluation (model time, eval/log.txt) | | %s | |" % (
            duration(ev["mean"]) + (" ± %d s" % ev["std"] if ev["std"] is not None else "")),
        "| this train.sh invocation (--wall) | | %s | |" % duration(w["train_sh_seconds"]),
        "",
        "Per iteration includes the stage's data loading and its periodic validations. A train.sh rerun skips the "
        "stages already done, so its own wall time counts only what it ran.%s" % (
            " With several seeds: the mean over seeds ± the sample standard deviation." if several else ""),
        "",
        "## Plots",
        "",
        "- Environment model losses (the paper's Figure 3), `envmodel_loss.png`: %s" % plots["envmodel_loss.png"],
        "",
        "  ![environment model losses](envmodel_loss.png)",
        "",
        "- Validation SR over iterations, `val_sr.png`: %s" % plots["val_sr.png"],
        "",
        "  ![validation SR](val_sr.png)",
        "",
        "- One val_unseen episode of the RPA model (the paper's Figure 5), `episode.png`%s: %s" % (
            " (seed %s)" % seeds[0] if several else "", plots["episode.png"]),
    ]
    if episode:
        lines.append("  %s: %s (scan %s), NE %.2f m, %s." % (episode["why"], episode["instr_id"], episode["scan"],
                                                           episode["NE"], "success" if episode["SR"] else "failure"))
    lines += ["", "  ![episode](episode.png)", ""]
    if several:
        lines += ["## Per seed", "", "Table 1, each seed:", "", per_seed_md(res["table1"], seeds), ""]
        if res["table2"] is not None:
            lines += ["Table 2, each seed:", "", per_seed_md(res["table2"], seeds), ""]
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
    for d in args.runs:
        if not os.path.isdir(d):
            print("error: %s is not a run directory" % d, file=sys.stderr)
            return 2
    out = args.out or (args.runs[0] if len(args.runs) == 1 else default_out(args.runs))
    if out is None:
        print("error: several run directories not all named <name>-s<seed>: give --out", file=sys.stderr)
        return 2
    try:
        runs = [collect_run(d) for d in args.runs]
        err = check_same_experiment(runs) if len(runs) > 1 else None
        if err:
            print("error: %s" % err, file=sys.stderr)
            return 2
        res = collect(runs, args.wall, args.commit, "python report.py " + shlex.join(argv))
        os.makedirs(out, exist_ok=True)
        runs = [{"run_dir": d, "seed": s} for d, s in zip(res["run_dirs"], res["seeds_of_runs"])]
        plots = {"envmodel_loss.png": plot_envmodel(runs, os.path.join(out, "envmodel_loss.png")),
                 "val_sr.png": plot_val_sr(runs, os.path.join(out, "val_sr.png"), res["val_max"])}
        plots["episode.png"], episode = plot_episode(res["run_dirs"][0], os.path.join(out, "episode.png"),
                                                     args.data_dir)
    except E.DataError as err:
        print("error: %s" % err, file=sys.stderr)
        return 2
    res["out_dir"], res["plots"], res["episode"] = os.path.abspath(out), plots, episode
    E.write_json(os.path.join(out, "results.json"), res)
    E.atomic_save(os.path.join(out, "results.md"), lambda f: f.write(render(res, plots, episode).encode()))
    status = 0
    if res["numpy_check"]["status"] == "differ":
        print("FAIL: the NumPy inference of the RPA model does not reproduce the PyTorch metrics: %s"
              % json.dumps([one["splits"] for one in res["numpy_check"]["per_seed"]]), file=sys.stderr)
        status = 1
    elif args.strict and res["missing"]:
        print("error: %d cells have no measurement, e.g. %s" % (len(res["missing"]), res["missing"][0]), file=sys.stderr)
        status = 2
    print(json.dumps({"results": os.path.join(out, "results.md"), "missing": len(res["missing"]),
                      "numpy": res["numpy_check"]["status"], "plots": plots}))
    return status


if __name__ == "__main__":
    sys.exit(main())

"""The files of a train.sh run folder, read and checked: which run writes which metrics file, the actions of a
policy read back from its trajectories, infer_numpy.py against PyTorch on the RPA model, and what one folder, or
the seeds of one preset, measured. NumPy on import: read_run imports torch and rpa.py to read the checkpoints.
A malformed file is a util.DataError that names it: one line and exit 2 from report.py."""
import glob
import json
import os
import re
import shutil
import tempfile

import numpy as np

import env_r2r as E
import util as U

SPLITS = ("val_seen", "val_unseen")
BASELINES = ("shortest", "random", "stop")  # the trivial agents of env_r2r.py
# the policies of the paper's Table 1 (and the controls), each diagnosed from its trajectories
TABLE1_RUNS = ("xe_teacher", "xe_sample", "rl", "rl_cont", "rpa", "rpa_zeros", "rpa_untrained", "rpa_plain")
ABLATION_RUNS = ("rl_global", "rl_success", "rl_discounted")  # Table 2's other rewards (ABLATION=1)
POLICY_RUNS = TABLE1_RUNS + ABLATION_RUNS  # each a folder with best.pt and last.pt, evaluated into eval/
STAGES = ("xe_teacher", "xe_sample", "rl", "rl_cont", "envmodel", "rpa", "rpa_zeros", "rpa_untrained",
          "rpa_plain") + ABLATION_RUNS  # the training stages' folders, in train.sh's order
# {checkpoint: metrics file, %s the split} of each run: a baseline's one file, a policy's last and best
FILES = {n: {"measured": "baseline_%s_%%s.json" % n} if n in BASELINES else
         {w: "eval/%s_%s_%%s.metrics.json" % (n, w) for w in ("last", "best")} for n in BASELINES + POLICY_RUNS}
NUMPY_TOL = 1e-9  # infer_numpy.py against PyTorch: each metric and pose within this, absolute
RUN_NAME = re.compile(r"^(?P<preset>[^-]+)-(?P<features>.+)-s(?P<seed>\d+)$")  # train.sh: <preset>-<features>-s<seed>
RUN_FIELDS = {"features", "data_dir", "seed", "device", "feedback", "reward", "iters", "predictor_residual",
              "imagination"}  # config fields that train.sh sets per run: the seeds of one preset may differ in them
RECORD = "record.json"  # a record's stand-in for the large files it leaves out (write_record, read_large)
LARGE = {"checkpoints", "numpy_check", "episodes", "diagnostics"}  # its keys
KEPT = re.compile(  # the files of a run that its record copies: each stage's log, done.json and metrics, the baselines
    r"^(baseline_\w+\.json|machines\.txt|[\w.-]+/(done\.json|log\.jsonl|wall_s|[\w.-]+\.metrics\.json|log\w*\.txt))$")
NO_OP = "no-op"  # a pose that does not change in mid-episode: camera up at the top or down at the bottom
ACTION_KINDS = E.ACTIONS + (NO_OP,)
MOVES = {(1, 0): "right", (-1, 0): "left", (0, 1): "up", (0, -1): "down"}  # (heading, elevation) in steps
UNDO = {"left": "right", "right": "left"}


def get(d, *keys):
    """d[k1][k2]..., None where a level is missing or not a dict."""
    for k in keys:
        d = d.get(k) if isinstance(d, dict) else None
    return d


def number(d, *keys):
    return get(d, *keys) if U.is_number(get(d, *keys)) else None


def is_episode(r):
    """{"instr_id": str, "trajectory": [[viewpoint, heading, elevation], ...]}, the start pose first."""
    poses = get(r, "trajectory")
    return isinstance(get(r, "instr_id"), str) and isinstance(poses, list) and len(poses) > 0 and all(
        isinstance(p, list) and len(p) == 3 and isinstance(p[0], str) and all(map(U.is_number, p[1:])) for p in poses)


def read(path, kind=None):
    """A JSON file, None when there is none; kind "metrics" ({metric: finite number}) or "results" (episodes)."""
    x = U.read_json(path) if os.path.isfile(path) else None
    if x is None or kind is None:
        return x
    if kind == "metrics" and isinstance(x, dict):
        for k, v in x.items():
            if not U.is_number(v):
                raise U.DataError("%s: %s is %s, not a finite number" % (path, k, json.dumps(v)[:40]))
    elif kind == "metrics" or not (isinstance(x, list) and all(map(is_episode, x))):
        raise U.DataError("%s is not a %s file" % (path, kind))
    return x


def derive_actions(trajectory, tol=1e-6):
    """The actions of one episode from its poses (the start, then one after each action): another viewpoint is
    forward, heading +-30 degrees right or left, elevation +-30 up or down; the same pose is stop when it is the
    last, else NO_OP; anything else is not one action (U.DataError)."""
    actions = []
    for k, (p, q) in enumerate(zip(trajectory[:-1], trajectory[1:])):
        dh, de = float(E.wrap(q[1] - p[1])), q[2] - p[2]
        move = [a for (h, e), a in MOVES.items()
                if abs(dh - h * E.HEADING_STEP) <= tol and abs(de - e * E.HEADING_STEP) <= tol]
        if q[0] == p[0] and not move and not (abs(dh) <= tol and abs(de) <= tol):
            raise U.DataError("poses %d and %d (%r -> %r) are not one action" % (k, k + 1, p, q))
        last = k + 2 == len(trajectory)
        actions.append("forward" if q[0] != p[0] else move[0] if move else "stop" if last else NO_OP)
    return actions


def action_stats(episodes):
    """Shares of each action, of turns that undo the previous one, of episodes that stop within two; lengths."""
    flat, lengths = [a for acts in episodes for a in acts], np.array([len(acts) for acts in episodes], dtype=float)
    turns = [(prev, a) for acts in episodes for prev, a in zip([None] + acts[:-1], acts) if a in UNDO]
    values = {"share_%s" % a: (flat.count(a) / len(flat) if flat else None) for a in ACTION_KINDS}
    values["turn_undo_share"] = sum(prev == UNDO[a] for prev, a in turns) / len(turns) if turns else None
    values["stop_within_2"] = float(np.mean(["stop" in acts[:2] for acts in episodes])) if episodes else None
    for name, q in (("length_mean", None), ("length_median", 50), ("length_p10", 10), ("length_p90", 90)):
        values[name] = None if not episodes else float(lengths.mean() if q is None else np.percentile(lengths, q))
    hist = {str(n): int(c) for n, c in zip(*np.unique(lengths.astype(int), return_counts=True))}
    return {"episodes": len(episodes), "actions": len(flat), "turns": len(turns), "length_histogram": hist,
            "values": values}


def mse_entry(p, model="model"):
    """The environment model's next-state MSE beside the two trivial predictors'; ratio: over the better one's."""
    e = {"model": number(p, model), **{k: number(p, k) for k in ("mean_state", "copy_state", "n")}}
    base = [b for b in (e["mean_state"], e["copy_state"]) if b is not None]
    exact = len(base) < 2 or min(base) <= 0  # no ratio: a baseline is missing, or exact
    return dict(e, ratio=None if e["model"] is None or exact else e["model"] / min(base))


def read_large(run, cells):
    """What the report reads from a run's large files, which a record (write_record) leaves out: each checkpoint's
    config and iteration; infer_numpy.py against PyTorch on the RPA model's trajectories; the instructions of each
    split; and each policy's actions, read from the trajectories of its last checkpoint ("name split": stats)."""
    import torch
    ckpts = {}
    for p in sorted(glob.glob(os.path.join(run, "*", "best.pt")) + glob.glob(os.path.join(run, "*", "last.pt"))):
        try:
            ckpt = torch.load(p, map_location="cpu", weights_only=True)
            ckpts[os.path.relpath(p, run)] = {"config": dict(ckpt["config"]), "iteration": ckpt["iteration"]}
        except Exception:  # a killed run's half-written checkpoint: report the rest
            pass
    splits = {}  # infer_numpy.py against PyTorch on the RPA best checkpoint: metrics within NUMPY_TOL, trajectories
    for s in SPLITS:
        stem = os.path.join(run, "eval", "%srpa_best_" + s)
        np_m, pt_m = (read(stem % p + ".metrics.json", "metrics") for p in ("numpy_", ""))
        pt, nq = (sorted(read(stem % p + ".results.json", "results") or [], key=lambda r: r["instr_id"])
                  for p in ("", "numpy_"))
        if np_m is None or pt_m is None:
            splits[s] = "not run" if np_m is None else "no PyTorch metrics to compare with"
            continue
        same = [r["instr_id"] for r in pt] == [r["instr_id"] for r in nq] and all(
            len(a["trajectory"]) == len(b["trajectory"]) and all(p[0] == q[0] and np.allclose(
                p[1:], q[1:], rtol=0, atol=NUMPY_TOL) for p, q in zip(a["trajectory"], b["trajectory"]))
            for a, b in zip(pt, nq))
        splits[s] = {"differ": {k: (pt_m.get(k), np_m.get(k)) for k in sorted(set(pt_m) | set(np_m))
                                if not (k in pt_m and k in np_m and abs(pt_m[k] - np_m[k]) <= NUMPY_TOL)},
                     "trajectories": "not compared (a results file is missing)" if not (pt and nq) else
                     "identical (%d episodes)" % len(pt) if same else "differ"}
    ok = all(isinstance(v, dict) and not v["differ"] and v["trajectories"] != "differ" for v in splits.values())
    numpy = {"status": "not run" if all(v == "not run" for v in splits.values()) else "equal" if ok else "differ",
             "splits": splits}
    listed = {s: sorted(glob.glob(os.path.join(run, "eval", "*_%s.results.json" % s))) for s in SPLITS}
    episodes = {s: len(read(f[0], "results")) for s, f in listed.items() if f}  # instructions of each split
    diagnostics = {}  # the actions of each policy's last checkpoint, read from its trajectories
    for n in TABLE1_RUNS:
        for s in SPLITS:
            stem = os.path.join(run, "eval", "%s_last_%s" % (n, s))
            results = read(stem + ".results.json", "results")
            diagnostics["%s %s" % (n, s)] = None
            if results is not None:
                try:
                    d = action_stats([derive_actions(r["trajectory"]) for r in results])
                except U.DataError as err:
                    raise U.DataError("%s.results.json: %s" % (stem, err)) from None
                d["values"].update(SR=get(cells[n, "last", s], "SR"),
                                   SR_shuffled=get(read(stem + ".shuffled.metrics.json", "metrics"), "SR"))
                diagnostics["%s %s" % (n, s)] = dict(d, source=os.path.relpath(stem, run) + ".results.json")
    return {"checkpoints": ckpts, "numpy_check": numpy, "episodes": episodes, "diagnostics": diagnostics}


def read_run(run):
    """What one run directory, or a record of one (write_record), measured; its preset, features and seed from its
    checkpoints, else from its name."""
    cells = {(n, w, s): read(os.path.join(run, f % s), "metrics")  # (run, checkpoint, split): its metrics
             for n, files in FILES.items() for w, f in files.items() for s in SPLITS}
    large = read(os.path.join(run, RECORD))
    if large is None:
        large = read_large(run, cells)
    elif not (isinstance(large, dict) and set(large) == LARGE and all(isinstance(large[k], dict) for k in LARGE)):
        raise U.DataError("%s is not a record's %s (an object of %s)" % (run, RECORD, ", ".join(sorted(LARGE))))
    ckpts = large["checkpoints"]
    configs = [c["config"] for c in ckpts.values()]
    main = get(ckpts, "rpa/best.pt", "config") or (configs[0] if configs else {})
    name, seeds = RUN_NAME.match(os.path.basename(os.path.abspath(run))), sorted({c.get("seed") for c in configs})
    preset = (name and name["preset"]) or "unknown (no checkpoint)"
    if main:
        import rpa
        preset = next((p for p in rpa.PRESETS if all(main.get(k) == v for k, v in rpa.dataclasses.asdict(
            rpa.make_config(p)).items() if k not in RUN_FIELDS)), "custom (no preset of rpa.py matches its config)")
    stages = {}  # wall seconds (done.json, summed over resumes) and iterations (log.jsonl) of each training stage
    for n in STAGES:
        path, log = os.path.join(run, n, "done.json"), U.read_log(os.path.join(run, n, "log.jsonl"))
        done = read(path)
        seconds = get(done, "seconds")
        if done is not None and not (isinstance(done, dict) and (seconds is None or U.is_number(seconds))):
            raise U.DataError("%s is not a stage's done.json (an object whose seconds is a number)" % path)
        if done is not None or log:
            stages[n] = {"seconds": seconds, "iterations": log[-1]["iteration"] if log else 0, "done": done is not None}
    envmodel = None  # the environment model at its last validation on val_unseen, overall and per action
    rows = [r for r in U.read_log(os.path.join(run, "envmodel", "log.jsonl"))
            if isinstance(get(r, "val", "val_unseen"), dict)]
    if rows:
        v = rows[-1]["val"]["val_unseen"]
        envmodel = dict({a: mse_entry(p) for a, p in (get(v, "per_action") or {}).items() if a in E.ACTIONS},
                        iteration=rows[-1]["iteration"], overall=dict(mse_entry(v, "l_transition"), n=None))
    machines = os.path.join(run, "machines.txt")  # train.sh: a line per invocation, its time and CPU
    machines = open(machines, errors="replace").read().splitlines() if os.path.isfile(machines) else []
    return {"run_dir": os.path.abspath(run), "config": main, "machines": machines, "val_max": main.get("val_max"),
            "preset": preset,
            "present": [n for n in STAGES if os.path.isdir(os.path.join(run, n))], "seeds_in_checkpoints": seeds,
            "features": main.get("features") or (name and name["features"]),
            "seed": seeds[0] if len(seeds) == 1 else (int(name["seed"]) if name and not seeds else None),
            "checkpoints": {n: {w + "_iteration": get(ckpts, "%s/%s.pt" % (n, w), "iteration")
                                for w in ("best", "last")} for n in POLICY_RUNS},
            "cells": cells, "stages": stages, "numpy_check": large["numpy_check"], "envmodel": envmodel,
            "episodes": large["episodes"], "large": large,
            "diagnostics": {(n, s): large["diagnostics"].get("%s %s" % (n, s)) for n in TABLE1_RUNS for s in SPLITS}}


def write_record(run, dest):
    """A record of a run folder, small enough to keep in git: its metrics, logs, done.json and baseline files
    copied into dest (a new folder), with RECORD in place of its checkpoints and trajectories (read_large).
    report.py reads it as it reads the run; only the episode plot, which needs the trajectories, is not drawn."""
    if not os.path.isdir(run):
        raise U.DataError("%s is not a run directory" % run)
    if os.path.exists(dest):
        raise U.DataError("%s exists: a record goes into a new folder" % dest)
    U.check_output(dest, [run])
    large = read_run(run)["large"]  # read and checked before anything is written
    tmp = None
    try:
        os.makedirs(os.path.dirname(os.path.abspath(dest)), exist_ok=True)
        tmp = tempfile.mkdtemp(dir=os.path.dirname(os.path.abspath(dest)), prefix=U.TMP_PREFIX)
        for folder, _, files in os.walk(run):
            for f in files:
                rel = os.path.relpath(os.path.join(folder, f), run)
                if KEPT.match(rel):
                    os.makedirs(os.path.join(tmp, os.path.dirname(rel)), exist_ok=True)
                    shutil.copy2(os.path.join(run, rel), os.path.join(tmp, rel))
        U.write_json(os.path.join(tmp, RECORD), large)
        os.rename(tmp, dest)
    except BaseException as err:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(err, OSError):
            raise U.DataError("cannot write the record %s: %s" % (dest, err.strerror or err)) from None
        raise


def read_runs(dirs, out, outputs):
    """The report's folder, checked before any work (--out, else the one run directory, else the common name of
    several without -s<seed>) with each file of outputs in it, and read_run of each directory, sorted by seed:
    several must be the seeds of one."""
    for d in dirs:
        if not os.path.isdir(d):
            raise U.DataError("%s is not a run directory" % d)
    stems = {re.sub(r"-s\d+$", "", os.path.normpath(d)) for d in dirs}
    named = len(stems) == 1 and all(re.search(r"-s\d+$", os.path.normpath(d)) for d in dirs)
    if not out and len(dirs) > 1 and not named:
        raise U.DataError("several run directories not all named <name>-s<seed>: give --out")
    out = out or (dirs[0] if len(dirs) == 1 else stems.pop())
    for name in outputs:
        U.check_output(os.path.join(out, name))
    runs = [read_run(d) for d in dirs]
    seeds, configs = [r["seed"] for r in runs], [r["config"] for r in runs if r["config"]]
    differ = sorted({k for c in configs for k in set(c) | set(configs[0])
                     if k not in RUN_FIELDS and c.get(k) != configs[0].get(k)})
    problems = ["cannot tell the seed of %s (checkpoints: %s; name not <preset>-<features>-s<seed>)" % (
        r["run_dir"], r["seeds_in_checkpoints"] or "none") for r in runs if r["seed"] is None]
    problems += ["the runs differ in %s: %s" % (key, ", ".join("%s %s" % (r["run_dir"], r[key]) for r in runs))
                 for key in ("preset", "features") if len({r[key] for r in runs}) > 1]
    problems += ["the runs' checkpoints differ in %s" % ", ".join(differ)] if differ else []
    problems += ["seed %s repeats: %s" % (s, ", ".join("%s seed %s" % (r["run_dir"], r["seed"]) for r in runs))
                 for s in sorted({s for s in seeds if seeds.count(s) > 1}, key=str)]
    if problems and len(runs) > 1:
        raise U.DataError(problems[0])
    return sorted(runs, key=lambda r: r["seed"] or 0), out

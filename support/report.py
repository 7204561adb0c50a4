"""The report of train.sh's runs beside the paper (Wang et al., ECCV 2018): results.md, results.json and plots.

results.json holds each cell of ours with its source file; the plots are envmodel_loss.png (Figure 3), val_sr.png,
episode.png (Figure 5) and, over several seeds, study.png (every model's val_unseen SR, one dot per seed) and
differences.png (each model minus each control, paired by seed: the verdict).

    python -m support.report runs/cpu-geometry-s0 [--wall 3600] [--strict]        # one run: writes into its directory
    python -m support.report runs/cpu-geometry-s0 runs/cpu-geometry-s1 [--out runs/cpu-geometry]   # seeds: mean ± sd
    python -m support.report runs/cpu-geometry-s1 --record results/cpu-geometry-s1   # a record to keep in git, then
    python -m support.report results/cpu-geometry-s0 results/cpu-geometry-s1         # the report from the records

Reads only what the pipeline measured; a missing file is "not run". Writes into the one run it reports alone (a
record: a plot it cannot draw keeps the record's file) or into a folder of its own, never into another run folder or
record. Exit 0; 1 when infer_numpy.py does not reproduce the PyTorch metrics or trajectories of RPA (a trajectory
that parts at a float32 tie, support/parity.py, counts as reproduced); 2 on bad input (one line, nothing written) or,
with --strict, an empty cell; 130 on Ctrl-C (one line).
What each row and table means: docs/results.md, "The report".
"""
import argparse
import functools
import glob
import io
import json
import math
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import textwrap

import matplotlib
import numpy as np

import env_r2r as E
from support.parity import NUMPY_TOL, is_episode, same_trajectory  # the NumPy check's comparison
from support.runs import read_log

matplotlib.use("Agg")  # no display needed
import matplotlib.pyplot as plt  # noqa: E402

# The files of a train.sh run folder
SPLITS = ("val_seen", "val_unseen")
BASELINES = ("shortest", "random", "stop")  # the trivial agents of env_r2r.py
# beyond the paper: RPA with the progress look-ahead (rpa.py's Config.progress) and its two controls
PROGRESS_RUNS = ("rpa_progress", "rpa_progress_zeros", "rl_cont_progress")
# the policies of the paper's Table 1 (and the controls), each diagnosed from its trajectories
TABLE1_RUNS = ("xe_teacher", "xe_sample", "rl", "rl_cont", "rpa", "rpa_zeros", "rpa_untrained",
               "rpa_plain") + PROGRESS_RUNS
ABLATION_RUNS = ("rl_global", "rl_success", "rl_discounted")  # Table 2's other rewards (ABLATION=1)
POLICY_RUNS = TABLE1_RUNS + ABLATION_RUNS  # each a folder with best.pt and last.pt, evaluated into eval/
STAGES = ("xe_teacher", "xe_sample", "rl", "rl_cont", "envmodel", "rpa", "rpa_zeros", "rpa_untrained") + \
    PROGRESS_RUNS + ("rpa_plain",) + ABLATION_RUNS  # the training stages' folders, in train.sh's order
# the stage whose last checkpoint each stage starts from (train.sh's --init); the others start from scratch
STARTS_FROM = {"rl": "xe_sample", **{n: "xe_sample" for n in ABLATION_RUNS},
               **{n: "rl" for n in ("rl_cont", "rpa", "rpa_zeros", "rpa_untrained", "rpa_plain") + PROGRESS_RUNS}}
IMAGINED = ("rpa", "rpa_progress")  # the policies whose look-ahead support/imagine.py analyses (imagine_<name>/)
# {checkpoint: metrics file, %s the split} of each run: a baseline's one file, a policy's last and best
FILES = {n: {"measured": "baseline_%s_%%s.json" % n} if n in BASELINES else
         {w: "eval/%s_%s_%%s.metrics.json" % (n, w) for w in ("last", "best")} for n in BASELINES + POLICY_RUNS}
TIE_TOL = 1e-5  # a trajectory that parts where NumPy's logits of its action and PyTorch's are within this is a tie
# of float32 rounding (support/parity.py; PyTorch's and NumPy's logits agree within 4e-6: docs/numpy.md, "Ties")
RUN_NAME = re.compile(r"^(?P<preset>[^-]+)-(?P<features>.+)-s(?P<seed>\d+)$")  # train.sh: <preset>-<features>-s<seed>
RUN_FIELDS = {"features", "data_dir", "seed", "device", "feedback", "reward", "iters", "predictor_residual",
              "imagination"}  # config fields that train.sh sets per run: the seeds of one preset may differ in them
RECORD = "record.json"  # a record's stand-in for the large files it leaves out (write_record, read_large)
LARGE = {"checkpoints", "numpy_check", "episodes", "diagnostics"}  # its keys
NUMPY_STATUS = ("equal", "differ", "not run")  # read_large's numpy_check statuses
# the files of a run that its record copies: each stage's log, done.json and metrics, the baselines, and what
# support/imagine.py measured (imagination.json, table.md; not its ~100 KB imagination.png, one decision's picture)
KEPT = re.compile(r"^(baseline_\w+\.json|machines\.txt|imagine_\w+/(imagination\.json|table\.md)|"
                  r"[\w.-]+/(done\.json|log\.jsonl|wall_s|[\w.-]+\.(metrics|parity)\.json|log\w*\.txt))$")
NO_OP = "no-op"  # a pose that does not change in mid-episode: camera up at the top or down at the bottom
ACTION_KINDS = E.ACTIONS + (NO_OP,)
MOVES = {(1, 0): "right", (-1, 0): "left", (0, 1): "up", (0, -1): "down"}  # (heading, elevation) in steps
UNDO = {"left": "right", "right": "left"}

# The report
COLUMNS = ("TL", "NE", "SR", "OSR", "SPL", "nDTW")  # the paper's four, then SPL and nDTW
OPTIONAL_RUNS = ("rpa_zeros", "rpa_untrained", "rpa_plain") + PROGRESS_RUNS  # rows shown only where a run has them
CONTROLS = ("rl_cont", "rpa_zeros", "rpa_untrained")  # "Is it the look-ahead?": RPA minus each
# The blocks of paired differences, each a model minus its controls: {key: (title, model, its name in a verdict,
# controls)}. The progress look-ahead against its two controls, each changing one thing, and against the paper's RPA.
COMPARISONS = {"lookahead": ("Is it the look-ahead?", "rpa", "RPA", CONTROLS),
               "progress": ("Does the progress look-ahead help?", "rpa_progress", "the variant",
                            ("rpa_progress_zeros", "rl_cont_progress", "rpa"))}
GATE = 0.5  # the progress look-ahead's gate: the Pearson r of its first imagined forward reward with the true one,
# where forward is available (support/imagine.py's forward_first_step), at least this
ORACLE_METRICS = ("SR", "SPL", "NE")  # of the learned look-ahead and of each oracle (support/imagine.py)
LAST_K = 4  # the study's measure, fixed before the runs, written in README: the mean of the val_unseen SR of the last
# four validations, every 50 iterations over each stage's last 150 iterations on the cpu preset
MEASURES = ("last checkpoint", "last %d validations" % LAST_K)  # the two measures of a policy, the second LAST_K's
PLOTS = {"envmodel_loss.png": "Environment model losses (the paper's Figure 3)",
         "val_sr.png": "Validation SR over iterations",
         "episode.png": "One val_unseen episode of the RPA model (the paper's Figure 5)",
         "study.png": "The study: each model's val_unseen SR, one dot per seed, beside the paper",
         "differences.png": "The verdict: each model minus each of its controls, paired by seed"}
OVER_SEEDS = ("study.png", "differences.png")  # drawn over several seeds only: one seed has no interval
SMALLEST_EFFECT = 2.0  # points of val_unseen SR: the smallest effect worth reporting, fixed before the second study's
# runs (docs/results.md, "Protocol"); differences.png draws it
ENVMODEL_TARGET = 0.5  # the environment model's next-state MSE over the better trivial predictor's
# (row, name): a baseline agent, a training run evaluated at its last and best checkpoints, or None: a row only the
# paper has (its Teacher- and Student-forcing rows are Anderson et al.'s models, CVPR 2018). A row the paper has
# not (Stop, the controls) has no paper numbers.
TABLE1 = [("Shortest", "shortest"), ("Random", "random"), ("Stop", "stop"), ("Teacher-forcing", "xe_teacher"),
          ("Student-forcing", None), ("XE", "xe_sample"), ("Model-free RL", "rl"),
          ("Model-free RL, continued", "rl_cont"), ("RPA", "rpa"), ("RPA, imagination removed (tau' = 0)", "rpa_zeros"),
          ("RPA, untrained environment model", "rpa_untrained"),
          ("RPA, the paper's stand-alone action predictor", "rpa_plain"),
          ("RPA, progress look-ahead (beyond the paper)", "rpa_progress"),
          ("RPA, progress look-ahead, tau' = 0 (the progress head an auxiliary loss alone)", "rpa_progress_zeros"),
          ("Model-free RL, continued, with the progress loss", "rl_cont_progress")]
TABLE2 = [("Global Distance", "rl_global"), ("Success", "rl_success"), ("Discounted", "rl_discounted"),
          ("Discounted & Success", "rl")]
LABEL = {name: label for label, name in TABLE1 if name and name not in BASELINES}
assert tuple(LABEL) == TABLE1_RUNS, "TABLE1_RUNS: the policies of TABLE1, in its order"
# The paper's numbers as printed, val_seen then val_unseen. Table 1: (TL, NE, SR, OSR); Table 2: (NE, SR, OSR).
PAPER_TABLE1 = {row: {s: dict(zip(("TL", "NE", "SR", "OSR"), v)) for s, v in zip(SPLITS, p)} for row, p in {
    "Shortest": ((10.19, 0.00, 100, 100), (9.48, 0.00, 100, 100)),
    "Random": ((9.58, 9.45, 15.9, 21.4), (9.77, 9.23, 16.3, 22.0)),
    "Teacher-forcing": ((10.95, 8.01, 27.1, 36.7), (10.67, 8.61, 19.6, 29.1)),
    "Student-forcing": ((11.33, 6.01, 38.6, 52.9), (8.39, 7.81, 21.8, 28.4)),
    "XE": ((11.51, 5.79, 40.2, 54.1), (8.94, 7.97, 21.3, 28.7)),
    "Model-free RL": ((10.88, 5.82, 41.9, 53.5), (8.75, 7.88, 21.5, 28.9)),
    "RPA": ((8.46, 5.56, 42.9, 52.6), (7.22, 7.65, 24.6, 31.8))}.items()}
PAPER_TABLE2 = {row: {s: dict(zip(("NE", "SR", "OSR"), v)) for s, v in zip(SPLITS, p)} for row, p in {
    "Global Distance": ((6.17, 35.5, 45.1), (8.20, 19.0, 25.6)), "Success": ((6.21, 37.8, 43.2), (8.17, 21.3, 26.7)),
    "Discounted": ((5.79, 40.5, 52.8), (7.74, 20.4, 28.5)),
    "Discounted & Success": ((5.82, 41.9, 53.5), (7.88, 21.5, 28.9))}.items()}
FEATURES = {"geometry": "geometry: the state features are geometric features computed from the navigation "
            "(connectivity) graphs by env_r2r.py, NOT the paper's ResNet-152 image features; the numbers are not "
            "comparable with the paper's",
            "view": "view: the geometric features of what the camera sees alone (forward target, elevation, frustum), "
            "computed from the navigation graphs, NOT the paper's ResNet-152 image features",
            "none": "none: all-zero state features (a language-only ablation, not the paper's setting)"}
PCT, F1, F2, F4 = (lambda v: "%.1f" % (100 * v)), "%.1f".__mod__, "%.2f".__mod__, "%.4f".__mod__
SHARES = [("share_" + a, a, PCT) for a in ACTION_KINDS]  # (key, column, format) of the diagnostics' tables
BEHAVIOUR = [("turn_undo_share", "turns undoing the previous action", PCT), ("length_mean", "mean length", F2),
             ("length_median", "median", F1), ("length_p10", "p10", F1), ("length_p90", "p90", F1),
             ("stop_within_2", "stops within 2 actions", PCT), ("SR", "SR", PCT),
             ("SR_shuffled", "SR, instructions shuffled", PCT)]
FRACTIONS = {key for key, _, f in SHARES + BEHAVIOUR if f is PCT}  # the diagnostics' values from 0 to 1
NO_PLACEHOLDER = "; no placeholder is written into a record"  # a plot's status ends so when there is no file of it


# ----------------------------------------------------------------------------------------------------------
# A train.sh run folder's files, read and checked


def get(d, *keys):
    """d[k1][k2]..., None where a level is missing or not a dict."""
    for k in keys:
        d = d.get(k) if isinstance(d, dict) else None
    return d


def number(d, *keys):
    return get(d, *keys) if E.is_number(get(d, *keys)) else None


def is_count(x):
    """An integer >= 0 (not a boolean): an iteration, a number of episodes."""
    return isinstance(x, int) and not isinstance(x, bool) and x >= 0


def read(path, kind=None):
    """A JSON file, None when there is none; kind "metrics" ({metric: finite number}) or "results" (episodes)."""
    x = E.read_json(path) if os.path.isfile(path) else None
    if x is None or kind is None:
        return x
    if kind == "metrics" and isinstance(x, dict):
        for k, v in x.items():
            if not E.is_number(v):
                raise E.DataError("%s: %s is %s, not a finite number" % (path, k, json.dumps(v)[:40]))
    elif kind == "metrics" or not (isinstance(x, list) and all(map(is_episode, x))):
        raise E.DataError("%s is not a %s file" % (path, kind))
    return x


def derive_actions(trajectory, tol=1e-6):
    """The actions of one episode from its poses (the start, then one after each action): another viewpoint is
    forward, heading +-30 degrees right or left, elevation +-30 up or down; the same pose is stop when it is the
    last, else NO_OP; anything else is not one action (E.DataError)."""
    actions = []
    for k, (p, q) in enumerate(zip(trajectory[:-1], trajectory[1:])):
        dh, de = float(E.wrap(q[1] - p[1])), q[2] - p[2]
        move = [a for (h, e), a in MOVES.items()
                if abs(dh - h * E.HEADING_STEP) <= tol and abs(de - e * E.HEADING_STEP) <= tol]
        if q[0] == p[0] and not move and not (abs(dh) <= tol and abs(de) <= tol):
            raise E.DataError("poses %d and %d (%r -> %r) are not one action" % (k, k + 1, p, q))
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


def split_status(splits):
    """The status of one checkpoint's NumPy check from its splits' comparisons (numpy_check): one of NUMPY_STATUS."""
    ok = all(isinstance(v, dict) and not v["differ"] and v["trajectories"] != "differ" for v in splits.values())
    return "not run" if all(v == "not run" for v in splits.values()) else "equal" if ok else "differ"


def both_status(statuses):
    """The status of the NumPy checks of several checkpoints together: "equal" only where each one run is."""
    run = [s for s in statuses if s != "not run"]
    return "not run" if not run else "differ" if any(s != "equal" for s in run) else "equal"


def ties_of(path, apart):
    """The parting steps (support/parity.py's file at path) of the episodes whose trajectories differ (apart), where
    each is a tie: NumPy's logit of its action and of PyTorch's within TIE_TOL; [] where there is no such file, it
    names other episodes, or one parting is not a tie."""
    x = read(path)
    if x is None:
        return []
    need(path, isinstance(x, dict) and isinstance(x.get("differ"), list) and all(
        isinstance(d, dict) and isinstance(d.get("instr_id"), str) and (d.get("gap") is None or E.is_number(
            d["gap"])) for d in x["differ"]), "the file", x, "support/parity.py's (differ: [{instr_id, gap}, ...])")
    ties = [{k: d.get(k) for k in ("instr_id", "step", "numpy", "pytorch", "gap")} for d in x["differ"]]
    ok = sorted(d["instr_id"] for d in ties) == sorted(apart) and all(
        d["gap"] is not None and 0 <= d["gap"] <= TIE_TOL for d in ties)
    return ties if ok else []


def numpy_check(run):
    """infer_numpy.py against PyTorch on the RPA model's trajectories, per split: its metrics within NUMPY_TOL, its
    trajectories the same. {"status": of the two checkpoints together (both_status), "splits": the best
    checkpoint's (where a record made before the last's check holds them), "last": {"status", "splits"}}."""
    checks = {}
    for w in ("best", "last"):
        splits = {}
        for s in SPLITS:
            stem = os.path.join(run, "eval", "%%srpa_%s_%s" % (w, s))
            np_m, pt_m = (read(stem % p + ".metrics.json", "metrics") for p in ("numpy_", ""))
            pt, nq = (sorted(read(stem % p + ".results.json", "results") or [], key=lambda r: r["instr_id"])
                      for p in ("", "numpy_"))
            if np_m is None or pt_m is None:
                splits[s] = "not run" if np_m is None else "no PyTorch metrics to compare with"
                continue
            same = [r["instr_id"] for r in pt] == [r["instr_id"] for r in nq]
            apart = [a["instr_id"] for a, b in zip(pt, nq)
                     if not same or not same_trajectory(a["trajectory"], b["trajectory"])]
            ties = ties_of(stem % "numpy_" + ".parity.json", apart) if apart else []
            splits[s] = {"differ": {k: (pt_m.get(k), np_m.get(k)) for k in sorted(set(pt_m) | set(np_m))
                                    if not (k in pt_m and k in np_m and abs(pt_m[k] - np_m[k]) <= NUMPY_TOL)},
                         "trajectories": "not compared (a results file is missing)" if not (pt and nq) else
                         "identical (%d episodes)" % len(pt) if not apart else
                         "identical but for %d tie%s of %d episodes" % (len(ties), "s"[:len(ties) > 1], len(pt))
                         if ties else "differ",
                         **({"ties": ties} if ties else {})}
        checks[w] = {"status": split_status(splits), "splits": splits}
    return {"status": both_status([c["status"] for c in checks.values()]), "splits": checks["best"]["splits"],
            "last": checks["last"]}


def read_large(run, cells):
    """What the report reads from a run's large files, which a record (write_record) leaves out: each checkpoint's
    config and iteration; infer_numpy.py against PyTorch on the RPA model's trajectories (numpy_check); the
    instructions of each split; and each policy's actions, read from the trajectories of its last checkpoint
    ("name split": stats)."""
    import torch
    ckpts = {}
    for p in sorted(glob.glob(os.path.join(run, "*", "best.pt")) + glob.glob(os.path.join(run, "*", "last.pt"))):
        try:
            ckpt = torch.load(p, map_location="cpu", weights_only=True)
            ckpts[os.path.relpath(p, run)] = {"config": dict(ckpt["config"]), "iteration": ckpt["iteration"]}
        except Exception:  # a killed run's half-written checkpoint: report the rest
            pass
    numpy = numpy_check(run)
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
                except E.DataError as err:
                    raise E.DataError("%s.results.json: %s" % (stem, err)) from None
                d["values"].update(SR=get(cells[n, "last", s], "SR"),
                                   SR_shuffled=get(read(stem + ".shuffled.metrics.json", "metrics"), "SR"))
                diagnostics["%s %s" % (n, s)] = dict(d, source=os.path.relpath(stem, run) + ".results.json")
    return {"checkpoints": ckpts, "numpy_check": numpy, "episodes": episodes, "diagnostics": diagnostics}


def need(path, ok, field, value, what):
    """Unless ok, one line naming the file path, the field and its value, and what it should be (env_r2r.need)."""
    E.need(ok, "%s: %s is %s, not %s" % (path, field, json.dumps(value)[:60], what))


NUMPY_LAST_BEFORE = {"status": "not run", "splits": {}, "why": "not in this record, made before train.sh checked the "
                     "last checkpoint"}  # read_run's numpy_check["last"] of such a record


def check_record(large, path):
    """A record's RECORD as read_large writes it, each field the report reads of the type and within the bounds it
    has there (each checkpoint's config as rpa.py checks a checkpoint's, as its flags); else one line naming the file
    and the field. A record made before the NumPy check of the last checkpoint (numpy_check without last) reads as
    one whose last check was not run (NUMPY_LAST_BEFORE)."""
    import rpa
    from support import runs
    check = functools.partial(need, path)
    check(isinstance(large, dict) and set(large) == LARGE and all(isinstance(large[k], dict) for k in LARGE),
          "the file", large, "a record's (an object of the objects %s)" % ", ".join(sorted(LARGE)))
    nc = large["numpy_check"]
    check(nc.get("status") in NUMPY_STATUS, "numpy_check.status", nc.get("status"), "one of " + ", ".join(NUMPY_STATUS))
    check(isinstance(nc.get("splits"), dict), "numpy_check.splits", nc.get("splits"), "an object")
    last = nc.setdefault("last", dict(NUMPY_LAST_BEFORE))
    check(isinstance(last, dict) and last.get("status") in NUMPY_STATUS and isinstance(last.get("splits"), dict),
          "numpy_check.last", last, "an object with a status (%s) and splits" % ", ".join(NUMPY_STATUS))
    for name, c in large["checkpoints"].items():
        field = "checkpoints[%s]" % json.dumps(name)
        check(isinstance(c, dict) and isinstance(c.get("config"), dict) and "seed" in c["config"], field, c,
              "an object with a config (holding a seed) and an iteration")
        check(is_count(c.get("iteration")), field + ".iteration", c.get("iteration"), "an integer >= 0")
        runs.config_from(c, rpa.Config, "%s: %s" % (path, field))
    for split, n in large["episodes"].items():
        check(is_count(n), "episodes.%s" % split, n, "an integer >= 0")
    for name, d in large["diagnostics"].items():
        field = "diagnostics[%s]" % json.dumps(name)
        check(d is None or isinstance(get(d, "values"), dict), field, d, "null or an object with values")
        if d is None:  # a policy not evaluated
            continue
        for key, _, _ in SHARES + BEHAVIOUR:
            v = d["values"].get(key, "missing")
            check(v is None or E.is_number(v) and 0 <= v <= (1 if key in FRACTIONS else math.inf),
                  "%s.values.%s" % (field, key), v, "null or a number from 0%s" % (" to 1" * (key in FRACTIONS)))
    return large


def last_k_sr(rows, split):
    """The mean SR on split of a policy stage's last LAST_K validations, read from its log.jsonl's rows: {"SR",
    "iterations", "why"}. Only where they are its final window: LAST_K validations within (LAST_K - 1) * spacing of
    its last iteration (spacing: the smallest gap between them, so evenly spaced), closer than the validations
    before them (the dense end of Config.val_last_k). Else SR None and why: an old log, validated every 250
    iterations, has no dense end, and far-apart checkpoints are not averaged."""
    its, sr = series(rows, "val", split, "SR")
    gaps = np.diff([0] + its)  # gaps[0]: from iteration 0 to the first validation
    spacing = int(min(gaps[-(LAST_K - 1):])) if len(its) >= LAST_K else None
    why = None
    if not rows:
        why = "not run"
    elif spacing is None:
        why = "n/a (%d validation%s)" % (len(its), "s" * (len(its) != 1))
    elif its[-1] != rows[-1]["iteration"]:
        why = "n/a (no validation at its last iteration, %d)" % rows[-1]["iteration"]
    elif its[-LAST_K] < its[-1] - (LAST_K - 1) * spacing:
        why = "n/a (its last %d validations, at iterations %s, are not evenly spaced)" % (
            LAST_K, ", ".join(map(str, its[-LAST_K:])))
    elif spacing >= gaps.max():  # no dense end: as far apart as all the others
        why = "n/a (validated every %d iterations)" % spacing
    return {"SR": None if why else float(np.mean(sr[-LAST_K:])), "iterations": its[-LAST_K:], "why": why}


def read_imagination(run, name):
    """What support/imagine.py measured of the policy name's look-ahead (train.sh: RUN/imagine_<name>/
    imagination.json), None where there is none: its split and episodes; the SR, SPL and NE of the learned look-ahead
    and of each oracle, with the oracle's label (as imagine.ORACLES labels it: read here, so that the report needs
    neither rpa nor the simulator); and, where forward is available, the Pearson r of the first imagined forward
    reward with the true one (forward_first_step), the progress look-ahead's gate (GATE). A field of the wrong type is
    one line naming the file and the field."""
    rel = os.path.join("imagine_" + name, "imagination.json")
    path = os.path.join(run, rel)
    x = read(path)
    if x is None:
        return None
    check = functools.partial(need, path)
    check(isinstance(x, dict), "the file", x, "an object (support/imagine.py's imagination.json)")
    check(isinstance(x.get("split"), str), "split", x.get("split"), "a split's name")
    check(is_count(x.get("episodes")), "episodes", x.get("episodes"), "an integer >= 0")
    oracles = x.get("oracles")
    check(isinstance(oracles, dict), "oracles", oracles, "an object {oracle: metrics and label}")
    for field, m in [("learned", x.get("learned"))] + [("oracles.%s" % k, v) for k, v in oracles.items()]:
        check(isinstance(m, dict), field, m, "an object of metrics")
        for k in ORACLE_METRICS:
            check(E.is_number(m.get(k)), "%s.%s" % (field, k), m.get(k), "a finite number")
        if field != "learned":
            check(isinstance(m.get("label"), str), field + ".label", m.get("label"), "a string")
    fwd = get(x, "forward_first_step", "forward available")
    field = "forward_first_step[\"forward available\"]"
    check(isinstance(fwd, dict) and is_count(fwd.get("n")), field, fwd, "an object with n, an integer >= 0")
    r = fwd.get("reward_pearson")
    check(r is None or E.is_number(r), field + ".reward_pearson", r, "null or a finite number")
    return {"source": rel, "split": x["split"], "episodes": x["episodes"],
            "learned": {k: x["learned"][k] for k in ORACLE_METRICS},
            "oracles": {o: {"label": m["label"], **{k: m[k] for k in ORACLE_METRICS}} for o, m in oracles.items()},
            "forward_available": {"n": fwd["n"], "reward_pearson": r}}


def read_run(run):
    """What one run directory, or a record of one (write_record), measured; its preset, features and seed from its
    checkpoints, else from its name."""
    cells = {(n, w, s): read(os.path.join(run, f % s), "metrics")  # (run, checkpoint, split): its metrics
             for n, files in FILES.items() for w, f in files.items() for s in SPLITS}
    large = read(os.path.join(run, RECORD))
    large = read_large(run, cells) if large is None else check_record(large, os.path.join(run, RECORD))
    imagine = {n: read_imagination(run, n) for n in IMAGINED}  # support/imagine.py's, where it ran
    ckpts = large["checkpoints"]
    configs = [c["config"] for c in ckpts.values()]
    main = get(ckpts, "rpa/best.pt", "config") or (configs[0] if configs else {})
    name, seeds = RUN_NAME.match(os.path.basename(os.path.abspath(run))), sorted({c.get("seed") for c in configs})
    preset = (name and name["preset"]) or "unknown (no checkpoint)"
    if main:
        import rpa
        # main.get(k, v): a field that an older checkpoint lacks (added to Config after it) holds nothing against it
        preset = next((p for p in rpa.PRESETS if all(main.get(k, v) == v for k, v in rpa.dataclasses.asdict(
            rpa.make_config(p)).items() if k not in RUN_FIELDS)), "custom (no preset of rpa.py matches its config)")
    stages = {}  # wall seconds (done.json, summed over resumes) and iterations (log.jsonl) of each training stage
    last_k = {}  # each policy stage's mean SR over its last LAST_K validations (log.jsonl), or why it has none
    for n in STAGES:
        path, log = os.path.join(run, n, "done.json"), read_log(os.path.join(run, n, "log.jsonl"))
        done = read(path)
        seconds = get(done, "seconds")
        if done is not None and not (isinstance(done, dict) and (seconds is None or E.is_number(seconds))):
            raise E.DataError("%s is not a stage's done.json (an object whose seconds is a number)" % path)
        if done is not None or log:
            stages[n] = {"seconds": seconds, "iterations": log[-1]["iteration"] if log else 0, "done": done is not None}
        if n in POLICY_RUNS:
            last_k[n] = {s: last_k_sr(log, s) for s in SPLITS}
    envmodel = None  # the environment model at its last validation on val_unseen, overall and per action
    rows = [r for r in read_log(os.path.join(run, "envmodel", "log.jsonl"))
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
            "cells": cells, "stages": stages, "last_k": last_k, "numpy_check": large["numpy_check"],
            "envmodel": envmodel, "imagine": imagine,
            "episodes": large["episodes"], "large": large,
            "diagnostics": {(n, s): large["diagnostics"].get("%s %s" % (n, s)) for n in TABLE1_RUNS for s in SPLITS}}


def write_record(run, dest):
    """A record of a run folder, small enough to keep in git: its metrics, logs, done.json and baseline files
    copied into dest (a new folder), with RECORD in place of its checkpoints and trajectories (read_large).
    The report reads it as it reads the run; only the episode plot, which needs the trajectories, is not drawn."""
    if not os.path.isdir(run):
        raise E.DataError("%s is not a run directory" % run)
    if os.path.exists(dest):
        raise E.DataError("%s exists: a record goes into a new folder" % dest)
    E.check_output(dest, [run])
    own_folder(dest, [run])
    large = read_run(run)["large"]  # read and checked before anything is written
    tmp = None
    try:
        os.makedirs(os.path.dirname(os.path.abspath(dest)), exist_ok=True)
        tmp = tempfile.mkdtemp(dir=os.path.dirname(os.path.abspath(dest)), prefix=E.TMP_PREFIX)
        for folder, _, files in os.walk(run):
            for f in files:
                rel = os.path.relpath(os.path.join(folder, f), run)
                if KEPT.match(rel):
                    os.makedirs(os.path.join(tmp, os.path.dirname(rel)), exist_ok=True)
                    shutil.copy2(os.path.join(run, rel), os.path.join(tmp, rel))
        E.write_json(os.path.join(tmp, RECORD), large)
        os.rename(tmp, dest)
    except BaseException as err:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(err, OSError):
            raise E.DataError("cannot write the record %s: %s" % (dest, err.strerror or err)) from None
        raise


def run_mark(folder):
    """What makes a folder a run folder or a record, a file in it (None: nothing does): E.run_mark's (an rpa.py run
    folder, as each stage of train.sh's is, or a record), or that of a stage folder in it (a train.sh run folder)."""
    for stage in ("",) + STAGES:
        mark = E.run_mark(os.path.join(folder, stage))
        if mark:
            return os.path.join(stage, mark)
    return None


def own_folder(out, reads, alone=False):
    """Refuse, before any work, an output folder that is, or lies in, a folder this command reads or any run folder
    or record (run_mark), compared as real paths (no link or `..` gets round it): a report writes into a folder of
    its own, or, alone=True, into the one run folder it reads and reports alone (its own report, or a record's)."""
    real, inputs = os.path.realpath(out), [os.path.realpath(d) for d in reads]
    if alone and inputs == [real]:
        return out
    folder = real
    while True:
        mark = run_mark(folder)
        if folder in inputs or mark:
            what = "a folder this report reads" if folder in inputs else "a run folder or record (it holds %s)" % mark
            raise E.DataError("%s %s %s: refusing to write there (a report goes into a folder of its own, or into the "
                              "one run it reports alone)" % (out, "is" if folder == real else "lies in %s," % folder,
                                                            what))
        if folder == os.path.dirname(folder):
            return out
        folder = os.path.dirname(folder)


def read_runs(dirs, out, outputs):
    """The report's folder, checked before any work (--out, else the one run directory, else the common name of
    several without -s<seed>; own_folder) with each file of outputs in it, and read_run of each directory, sorted
    by seed: several must be the seeds of one."""
    for d in dirs:
        if not os.path.isdir(d):
            raise E.DataError("%s is not a run directory" % d)
    stems = {re.sub(r"-s\d+$", "", os.path.normpath(d)) for d in dirs}
    named = len(stems) == 1 and all(re.search(r"-s\d+$", os.path.normpath(d)) for d in dirs)
    if not out and len(dirs) > 1 and not named:
        raise E.DataError("several run directories not all named <name>-s<seed>: give --out")
    out = own_folder(out or (dirs[0] if len(dirs) == 1 else stems.pop()), dirs, alone=len(dirs) == 1)
    for name in outputs:
        E.check_output(os.path.join(out, name), own=out)
    runs = [read_run(d) for d in dirs]
    seeds, configs = [r["seed"] for r in runs], [r["config"] for r in runs if r["config"]]
    # A field that a checkpoint lacks, older than it, reads as rpa.Config's default: the code before the field ran
    # so (no progress head, no dense validations at the end: val_last_k 0). A record of that code and one of today's
    # cpu preset so differ in val_last_k, and are refused: the last-K measure of the one has no counterpart in the
    # other, so their seeds are reported apart rather than combined.
    default = {}
    if configs:
        import rpa
        default = rpa.dataclasses.asdict(rpa.Config())
    field = lambda c, k: c.get(k, default.get(k))  # noqa: E731
    differ = sorted({k for c in configs for k in set(c) | set(configs[0])
                     if k not in RUN_FIELDS and field(c, k) != field(configs[0], k)})
    problems = ["cannot tell the seed of %s (checkpoints: %s; name not <preset>-<features>-s<seed>)" % (
        r["run_dir"], r["seeds_in_checkpoints"] or "none") for r in runs if r["seed"] is None]
    problems += ["the runs differ in %s: %s" % (key, ", ".join("%s %s" % (r["run_dir"], r[key]) for r in runs))
                 for key in ("preset", "features") if len({r[key] for r in runs}) > 1]
    problems += ["the runs' checkpoints differ in %s" % "; ".join("%s (%s)" % (k, ", ".join(
        "%s %s%s" % (os.path.basename(r["run_dir"]), json.dumps(field(r["config"], k)),
                     " (its checkpoint predates the field: the default)" * (k not in r["config"]))
        for r in runs if r["config"])) for k in differ)] if differ else []
    problems += ["seed %s repeats: %s" % (s, ", ".join("%s seed %s" % (r["run_dir"], r["seed"]) for r in runs))
                 for s in sorted({s for s in seeds if seeds.count(s) > 1}, key=str)]
    if problems and len(runs) > 1:
        raise E.DataError(problems[0])
    return sorted(runs, key=lambda r: r["seed"] or 0), out


# ----------------------------------------------------------------------------------------------------------
# The report


def summaries(dicts, keys=None):
    """{key: {"mean", "std", "n"}} over one dict a seed, of the finite numbers; std: sample (ddof=1), from two."""
    out = {}
    for k in keys or sorted({k for d in dicts if d for k in d}):
        v = [float(x) for x in (get(d, k) for d in dicts) if E.is_number(x)]
        out[k] = {"mean": float(np.mean(v)) if v else None, "std": float(np.std(v, ddof=1)) if len(v) >= 2 else None,
                  "n": len(v)}
    return out


def with_seeds(runs, values):
    return [dict(v, seed=r["seed"]) if v else {"seed": r["seed"], "status": "not run"} for r, v in zip(runs, values)]


def build_table(runs, rows, paper):
    """Table 1 or 2: each row with our cells (one seed's metrics, or their means, std and n) and the paper's."""
    table = []
    for label, name in rows:
        if name in OPTIONAL_RUNS and not any(name in r["present"] for r in runs):
            continue
        ours = {}
        for w, f in FILES.get(name, {}).items():
            for s in SPLITS:
                ms = [r["cells"][name, w, s] for r in runs]
                st = summaries(ms)
                mean = {k: v["mean"] for k, v in st.items()} if any(m is not None for m in ms) else None
                ours.setdefault(w, {})[s] = {
                    "source": f % s, "metrics": ms[0] if len(ms) == 1 else mean,
                    "std": {k: v["std"] for k, v in st.items()}, "n": {k: v["n"] for k, v in st.items()},
                    "per_seed": [{"seed": r["seed"], "metrics": m} for r, m in zip(runs, ms)]}
        cells = paper.get(label, {})  # the paper's, SR and OSR as fractions
        table.append({"row": label, "name": name, "ours": ours, "paper": {
            s: {k: v / 100 if k in ("SR", "OSR") else v for k, v in c.items()} for s, c in cells.items()}})
    return table


def paired_t(diffs, verdicts=("RPA ahead", "RPA behind")):
    """The mean of paired differences, its two-sided 95 % interval by Student's t over the seeds, and the two
    one-sided 95 % bounds of the equivalence test (TOST): U, the largest gain of the model (RPA) over the control the
    data leave open, and the TOST margin, the smallest delta for which both one-sided tests at 5 % reject
    |difference| >= delta. The verdict: verdicts[0] where the interval lies above 0, verdicts[1] where below."""
    n, mean = len(diffs), float(np.mean(diffs)) if diffs else None
    out = {"n": n, "differences": diffs, "mean": mean, "sd": None, "t": None, "ci": None, "t_one_sided": None,
           "U": None, "L": None, "tost_margin": None,
           "test": "paired t, %d seed%s, two-sided 95 %%" % (n, "s" * (n != 1)),
           "verdict": "not run" if n == 0 else "no difference shown (the interval needs at least two seeds)"}
    if n >= 2:
        import scipy.stats
        sd = float(np.std(diffs, ddof=1))
        t, t1 = (float(scipy.stats.t.ppf(q, n - 1)) for q in (0.975, 0.95))  # two-sided 95 %, one-sided 95 %
        lo, hi = mean - t * sd / math.sqrt(n), mean + t * sd / math.sqrt(n)  # mean ± t_{0.975, n-1} · sd / √n
        low, up = mean - t1 * sd / math.sqrt(n), mean + t1 * sd / math.sqrt(n)  # L, U: mean ∓ t_{0.95} · sd / √n
        out.update(sd=sd, t=t, ci=[lo, hi], t_one_sided=t1, U=up, L=low, tost_margin=max(up, -low),
                   verdict=verdicts[0] if lo > 0 else verdicts[1] if hi < 0 else "no difference shown")
    return out


def comparison(runs, key):
    """The block COMPARISONS[key]: its model minus each control, paired by seed, in points: SR by both measures, SPL
    of the last checkpoint; and its headline measure, the last LAST_K validations where every seed's model and
    controls (those it ran) have them, else the last checkpoint, with each stage and split that lacks them and why."""
    title, model, who, controls = COMPARISONS[key]
    lacking = ["seed %s's %s, %s: %s" % (r["seed"], n, s, r["last_k"][n][s]["why"]) for r in runs
               for n in (model,) + controls if n == model or n in r["present"] for s in ("val_unseen", "val_seen")
               if r["last_k"][n][s]["SR"] is None]
    headline = {"measure": MEASURES[0] if lacking else MEASURES[1], "lacking": lacking}
    out = {}
    for ctrl in controls:
        out[ctrl] = {"row": LABEL[ctrl], "sources": {}, "sources_last_k": ["%s/log.jsonl" % n for n in (model, ctrl)]}
        for s in ("val_unseen", "val_seen"):
            out[ctrl]["sources"][s] = [FILES[n]["last"] % s for n in (model, ctrl)]
            for col, measure in (("SR", MEASURES[0]), ("SR", MEASURES[1]), ("SPL", MEASURES[0])):
                dense = measure == MEASURES[1]
                value = (lambda r, n: r["last_k"][n][s]["SR"]) if dense else (  # noqa: E731
                    lambda r, n: number(r["cells"][n, "last", s], col))
                pairs = [{"seed": r["seed"], "model": value(r, model), "control": value(r, ctrl)} for r in runs]
                pairs = [p for p in pairs if p["model"] is not None and p["control"] is not None]
                why = sorted({r["last_k"][n][s]["why"] for r in runs for n in (model, ctrl)
                              if dense and r["last_k"][n][s]["SR"] is None})  # why a seed has no pair
                st = paired_t([100 * (p["model"] - p["control"]) for p in pairs], (who + " ahead", who + " behind"))
                if not pairs and any(w.startswith("n/a") for w in why):
                    st["verdict"] = "n/a"  # run, but no seed validated densely at its end
                out[ctrl]["%s %s" % (s, col) + (", " + measure) * dense] = dict(
                    st, pairs=pairs, split=s, metric=col, measure=measure, headline=measure == headline["measure"],
                    why_missing=why)
    return {"title": title, "model": model, "row": LABEL[model], "who": who, "headline": headline, "controls": out}


def oracles(runs, name):
    """support/imagine.py's oracles of the policy name, None where no seed has them: the learned look-ahead's and each
    oracle's SR, SPL and NE over the seeds, and each oracle minus the learned look-ahead, paired by seed (SR and SPL
    in points, NE in metres)."""
    per = [r["imagine"][name] for r in runs]
    if not any(per):
        return None
    names = list(dict.fromkeys(o for p in per if p for o in p["oracles"]))  # in support/imagine.py's order

    def minus(o, k):  # the oracle o minus the learned look-ahead in the metric k
        pairs = [{"seed": r["seed"], "oracle": p["oracles"][o][k], "learned": p["learned"][k]}
                 for r, p in zip(runs, per) if p and o in p["oracles"]]
        scale = 1 if k == "NE" else 100  # metres; points of a fraction
        return dict(paired_t([scale * (p["oracle"] - p["learned"]) for p in pairs],
                             ("the oracle higher", "the oracle lower")), pairs=pairs)
    return {"row": LABEL[name], "source": "imagine_%s/imagination.json" % name,
            "labels": {o: next(p["oracles"][o]["label"] for p in per if p and o in p["oracles"]) for o in names},
            "learned": summaries([get(p, "learned") for p in per], ORACLE_METRICS),
            "oracles": {o: summaries([get(p, "oracles", o) for p in per], ORACLE_METRICS) for o in names},
            "minus_learned": {o: {k: minus(o, k) for k in ORACLE_METRICS} for o in names},
            "per_seed": with_seeds(runs, per)}


def gate(runs, name):
    """The progress look-ahead's gate on the policy name's imagination.json: each seed's Pearson r of the first
    imagined forward reward with the true one where forward is available, their mean, each against GATE (pass: at
    least GATE); None where no seed has it."""
    per = [r["imagine"][name] for r in runs]
    if not any(per):
        return None
    word = lambda r: "n/a (r undefined)" if r is None else "pass" if r >= GATE else "fail"  # noqa: E731
    seeds = [{"seed": run["seed"], "r": p["forward_available"]["reward_pearson"], "n": p["forward_available"]["n"]}
             if p else {"seed": run["seed"], "r": None, "status": "not run"} for run, p in zip(runs, per)]
    rs = [p["r"] for p in seeds if p["r"] is not None]
    mean = float(np.mean(rs)) if rs else None
    return {"row": LABEL[name], "source": "imagine_%s/imagination.json" % name,
            "per_seed": [dict(p, verdict=p.get("status") or word(p["r"])) for p in seeds],
            "mean": mean, "n": len(rs), "verdict": word(mean)}


def code_commit(root=os.path.dirname(os.path.dirname(os.path.abspath(__file__)))):
    """The code's commit (git describe), "-dirty" when a tracked code file differs from it: results, records and docs
    written since do not count (train.sh's machine() says the same of the code that trained)."""
    git = ["git", "-C", root]
    try:
        commit = subprocess.run(git + ["describe", "--always"], capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(git + ["diff", "--quiet", "HEAD", "--", "*.py", "train.sh", "requirements.txt"],
                               capture_output=True).returncode
    except OSError:
        return ""
    return commit + ("-dirty" if commit and dirty else "")


def collect(runs, wall=None, commit=None, report_command=None):
    """Everything the report says, as one JSON-able dict (results.json)."""
    first, seeds, env = runs[0], [r["seed"] for r in runs], [r["envmodel"] for r in runs]
    commit = commit or code_commit()
    def over_seeds(statuses):  # the NumPy check's status over the seeds
        got = set(statuses)
        return "differ" if "differ" in got else got.pop() if len(got) == 1 else "not run for seed %s" % (
            ", ".join(str(r["seed"]) for r, s in zip(runs, statuses) if s != "equal"))
    status = over_seeds([r["numpy_check"]["status"] for r in runs])
    numpy_checkpoints = {"best": over_seeds([split_status(r["numpy_check"]["splits"]) for r in runs]),
                         "last": over_seeds([r["numpy_check"]["last"]["status"] for r in runs])}
    has = lambda n: any(n in r["present"] for r in runs)  # noqa: E731
    labels = dict(LABEL, **{n: "Model-free RL, %s reward" % label for label, n in TABLE2 if n != "rl"})
    last_k = {n: {"row": labels[n], **{s: {  # each policy's SR by the two measures, over the seeds
        MEASURES[0]: summaries([r["cells"][n, "last", s] for r in runs], ("SR",))["SR"],
        MEASURES[1]: summaries([r["last_k"][n][s] for r in runs], ("SR",))["SR"],
        "per_seed": with_seeds(runs, [r["last_k"][n][s] for r in runs])} for s in SPLITS}}
        for n in POLICY_RUNS if has(n)}
    features = first["features"] or ""
    res = {"run_dirs": [r["run_dir"] for r in runs], "seeds_of_runs": seeds, "preset": first["preset"],
           "features": first["features"], "val_max": first["val_max"], "episodes": first["episodes"],
           "feature_note": "%s: ResNet-152 image features, the paper's setting" % features if features.startswith(
               "resnet") else FEATURES.get(features, "unknown (no checkpoint to read it from)"),
           "commit": commit or "unknown", "command": report_command,
           "machines": [{"seed": r["seed"], "invocations": r["machines"]} for r in runs],
           "seeds": (first["seeds_in_checkpoints"] or [s for s in seeds if s is not None]) if len(runs) == 1 else seeds,
           "checkpoints": {n: {k: [r["checkpoints"][n][k] for r in runs] for k in ("best_iteration", "last_iteration")}
                           for n in POLICY_RUNS if any(any(r["checkpoints"][n].values()) for r in runs)},
           "table1": build_table(runs, TABLE1, PAPER_TABLE1),
           "comparisons": {k: comparison(runs, k) for k, c in COMPARISONS.items()
                           if c[1] not in OPTIONAL_RUNS or has(c[1])},  # the progress block where it ran
           "oracles": {n: o for n in IMAGINED for o in [oracles(runs, n)] if o},
           "gate": {"threshold": GATE, "what": "the Pearson r of the first imagined forward reward with the true one, "
                    "where forward is available (imagination.json: forward_first_step, forward available, "
                    "reward_pearson); pass: at least the threshold",
                    "models": {n: g for n in IMAGINED for g in [gate(runs, n)] if g}},
           "last_k": {"k": LAST_K, "measures": MEASURES, "models": last_k},
           "table2": build_table(runs, TABLE2, PAPER_TABLE2) if any(map(has, ABLATION_RUNS)) else None,
           "envmodel": {"split": "val_unseen", "target_ratio": ENVMODEL_TARGET, "per_seed": with_seeds(runs, env),
                        "summary": {k: summaries([get(p, k) for p in env], ("model", "mean_state", "copy_state",
                                                                          "ratio", "n"))
                                    for k in ("overall",) + E.ACTIONS if any(get(p, k) for p in env)}},
           "numpy_check": {"tolerance": NUMPY_TOL, "status": status, "checkpoints": numpy_checkpoints,
                           "per_seed": with_seeds(runs, [r["numpy_check"] for r in runs])},
           "wall": {"train_sh_seconds": wall, "stages": {}},
           "diagnostics": {n: {s: {"source": "eval/%s_last_%s.results.json" % (n, s), "per_seed": with_seeds(runs, per),
                                   "summary": summaries([get(d, "values") for d in per])}
                               for s in SPLITS for per in [[r["diagnostics"][n, s] for r in runs]]}
                           for n in LABEL if n not in OPTIONAL_RUNS or has(n)}}
    for name in STAGES:
        per = [r["stages"].get(name) for r in runs]
        st = summaries(per, ("seconds", "iterations"))
        if any(per):
            res["wall"]["stages"][name] = {"seconds": st["seconds"]["mean"], "iterations": st["iterations"]["mean"],
                                           "done": all(get(p, "done") for p in per), "per_seed": with_seeds(runs, per)}
    res["missing"] = ["%s | %s | %s | %s | %s" % (title, row["row"], variant, split, col) + (
        " | seed %s" % one["seed"] if len(runs) > 1 else "")
        for title, table in (("Table 1", res["table1"]), ("Table 2", res["table2"] or [])) for row in table
        for variant, splits in row["ours"].items() for split, cell in splits.items() for one in cell["per_seed"]
        for col in COLUMNS if number(one["metrics"], col) is None]
    res["missing"] += ["NumPy check | %s" % status] if status != "equal" else []
    return res


# --- Plots, drawn in memory: each plot function returns a figure, or why it has none


def series(rows, *keys):
    pts = [(r["iteration"], number(r, *keys)) for r in rows if number(r, *keys) is not None]
    return [i for i, _ in pts], [v for _, v in pts]


def plot_envmodel(runs):
    """The paper's Figure 3: l_transition and l_reward, train per iteration, val points, and the val MSE of the two
    trivial predictors (dashed: the mean next state, dotted: a copy of the current state)."""
    logs = [rows for rows in (read_log(os.path.join(r["run_dir"], "envmodel", "log.jsonl")) for r in runs) if rows]
    if not logs:
        return "no envmodel/log.jsonl"
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    for ax, key in zip(axes, ("l_transition", "l_reward")):
        curves = [((key,), "-", "0.6", "train (per iteration)")] + [
            (("val", s, what), style, "C%d" % k, "%s, %s" % (s, what)) for k, s in enumerate(SPLITS)
            for what, style in ((key, "os"[k] + "-"), ("mean_state", "--"), ("copy_state", ":"))
            if what == key or key == "l_transition"]  # the trivial predictors predict the next state only
        for j, rows in enumerate(logs):  # one set of lines per seed, the first labelled
            for keys, style, color, label in curves:
                its, values = series(rows, *keys)
                if its:
                    ax.plot(its, values, style, color=color, alpha=0.5 if j else 1.0, label=None if j else label)
        ax.set(xlabel="iteration", ylabel=key, title=key)
        ax.legend(fontsize=7)
    return fig


def random_sr(res, split):
    """Our random agent's SR on split (its mean over the seeds), or None."""
    return get(next((r for r in res["table1"] if r["name"] == "random"), None), "ours", "measured", split,
               "metrics", "SR")


def plot_val_sr(runs, val_max, random=None):
    """Validation SR of every policy phase over iterations, a star at the iteration its best.pt holds. A stage
    that starts from another's last checkpoint (train.sh's --init: STARTS_FROM) begins where that one ends, so
    the x axis counts the iterations of the whole chain; random: {split: our random agent's SR}, a dashed line."""
    logs = [(n, r["checkpoints"][n]["best_iteration"], read_log(os.path.join(r["run_dir"], n, "log.jsonl")), k)
            for n in POLICY_RUNS for k, r in enumerate(runs)]
    last = {(n, k): max((row["iteration"] for row in rows), default=0) for n, _, rows, k in logs}

    def start(name, k):  # the iteration of the chain at which stage name of seed k begins
        parent = STARTS_FROM.get(name)
        return start(parent, k) + last[parent, k] if parent else 0

    logs = [x for x in logs if any(series(x[2], "val", s, "SR")[0] for s in SPLITS)]
    if not logs:
        return "no policy phase has logged a validation"
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2), sharey=True)
    color = {name: "C%d" % k for k, name in enumerate(dict.fromkeys(n for n, _, _, _ in logs))}
    for ax, split in zip(axes, SPLITS):
        for j, (name, best, rows, k) in enumerate(logs):  # one line per run and seed, the first of a run labelled
            its, sr = series(rows, "val", split, "SR")
            x0 = start(name, k)
            pts = dict(zip(its, [100 * v for v in sr]))
            ax.plot([x0 + i for i in pts], list(pts.values()), "o-", ms=3, color=color[name],
                    label=None if name in [n for n, _, _, _ in logs[:j]] else name)
            if best in pts:
                ax.plot([x0 + best], [pts[best]], "*", ms=12, color=color[name])
        if (random or {}).get(split) is not None:
            ax.axhline(100 * random[split], ls="--", color="0.5", gid="random", label="random agent")
        ax.set(title=split, xlabel="iteration of the chain (XE, then RL from it, then the stages from RL)",
               ylabel="SR (%)")
    axes[1].legend(*axes[0].get_legend_handles_labels(), title="phase (star: best.pt)", fontsize=8,
                   loc="center left", bbox_to_anchor=(1.02, 0.5))
    fig.suptitle("Validation SR (%s)" % ("the first %d instructions" % val_max if val_max else "all instructions"))
    return fig


def draw_seeds(ax, y, values, st, gid, spread):
    """One row of study.png or differences.png at height y: each seed's value as a dot (side by side within
    +-spread), their mean and its 95 % interval (st, paired_t's), each artist's gid "seeds GID", "mean GID",
    "interval GID"."""
    offsets = np.linspace(-spread, spread, len(values)) if len(values) > 1 else [0.0]
    ax.plot(values, y + np.asarray(offsets), "o", ms=5, color="C0", alpha=0.7, gid="seeds " + gid, label="one seed")
    ax.plot([st["mean"]], [y], "|", ms=16, mew=2.5, color="k", gid="mean " + gid, label="mean, 95 % interval (t)")
    if st["ci"]:
        ax.plot(st["ci"], [y, y], "-", lw=1.5, color="k", gid="interval " + gid)


def study_title(res, right):
    """The title of study.png and differences.png: preset, seeds, what stands on the right, and the state features
    (geometry: ..., NOT the paper's ...)."""
    state = "\n".join(textwrap.wrap(res["feature_note"].split(";")[0], 90))
    return "%s preset, seeds %s: %s on the right\nstate: %s" % (res["preset"], ", ".join(map(str, res["seeds"])),
                                                               right, state)


def plot_study(res):
    """study.png, from the cells of results.json: for each model row (Table 1's policies, then Table 2's other
    rewards) each seed's val_unseen SR as a dot, the mean with its 95 % interval (Student's t over the seeds, as
    paired_t computes it for differences), the paper's value as a diamond where it has one, and our random agent's
    mean SR as a dashed line. The SR is the study's measure, the mean of the last LAST_K validations, where every
    row has it for each of its seeds; else every row's last checkpoint (a study of older logs). Each artist's gid
    names what it is ("seeds rpa", "mean rpa", "interval rpa", "paper rpa", "random"), so that a test reads back
    what was drawn."""
    rows = []  # (name, label, each seed's SR of the last checkpoint and of the last LAST_K validations, paper's SR)
    for table, rewards in (("table1", False), ("table2", True)):
        for row in res[table] or []:
            if row["name"] not in POLICY_RUNS or rewards and row["name"] == "rl":  # Table 2's rl is Table 1's row
                continue
            per_seed = [p for p in get(row, "ours", "last", "val_unseen", "per_seed") or []]
            measured = [p for p in per_seed if number(p["metrics"], "SR") is not None]
            if not measured:
                continue
            label = "Model-free RL, %s reward" % row["row"] if rewards else row["row"]
            if len(measured) < len(per_seed):
                label += " (seeds %s)" % ", ".join(str(p["seed"]) for p in measured)
            last_k = {p["seed"]: p.get("SR") for p in get(res, "last_k", "models", row["name"], "val_unseen",
                                                           "per_seed") or []}
            rows.append((row["name"], label, [100 * p["metrics"]["SR"] for p in measured],
                         [None if last_k.get(p["seed"]) is None else 100 * last_k[p["seed"]] for p in measured],
                         get(row, "paper", "val_unseen", "SR")))
    dense = bool(rows) and all(None not in k for _, _, _, k, _ in rows)
    rows = [(name, label, k if dense else sr, paired_t(k if dense else sr), paper)
            for name, label, sr, k, paper in rows]
    if not rows:
        return "no last checkpoint has a val_unseen SR"
    random = random_sr(res, "val_unseen")
    fig, ax = plt.subplots(figsize=(11, 1.8 + 0.42 * len(rows)))
    for y, (name, label, sr, st, paper) in enumerate(rows):
        draw_seeds(ax, y, sr, st, name, 0.12)
        if paper is not None:
            ax.plot([100 * paper], [y], "D", ms=6, color="C3", gid="paper " + name,
                    label="the paper (its Table 1 or 2)")
        ax.text(1.01, y, "%.1f" % st["mean"] + (" [%.1f, %.1f]" % tuple(st["ci"]) if st["ci"] else ""),
                transform=ax.get_yaxis_transform(), va="center", fontsize=8)
    if random is not None:
        ax.axvline(100 * random, ls="--", color="0.5", gid="random", label="random agent (ours, mean)")
    ax.set_yticks(range(len(rows)), [r[1] for r in rows], fontsize=8)
    ax.set_ylim(len(rows) - 0.5, -0.5)  # the first row on top
    ax.set_xlim(0, 5 * math.ceil(max(max(r[2]) for r in rows) / 5) + 1)  # from 0: the legend fits on the left
    ax.grid(axis="x", color="0.9")
    ax.set_xlabel("val_unseen SR (%%), greedy decoding: %s" % (
        "the mean of the last %d validations\n(the study's measure), on %s" % (LAST_K, "the first %d instructions" % (
            res["val_max"]) if res["val_max"] else "every instruction") if dense
        else "last checkpoints, on every instruction"))
    handles = dict(zip(*ax.get_legend_handles_labels()[::-1]))  # one legend entry a label (its artists look alike)
    ax.legend(handles.values(), handles.keys(), fontsize=7, loc="center left")
    ax.set_title(study_title(res, "mean [95 % interval]"), fontsize=8)
    return fig


def plot_differences(res):
    """differences.png, from the comparisons of results.json: each model minus each of its controls in val_unseen SR,
    in points, by the block's headline measure (the mean of the last LAST_K validations, else the last checkpoint):
    each seed's paired difference as a dot, their mean with its two-sided 95 % interval and U, the one-sided 95 %
    bound (paired_t); 0 and the smallest effect worth reporting, +-SMALLEST_EFFECT, as lines. Each artist's gid names
    what it is ("seeds rpa-rl_cont", "mean ...", "interval ...", "U ...", "zero", "smallest effect"), so that a test
    reads back what was drawn."""
    rows = []  # (gid, label, the paired_t of the headline val_unseen SR), block by block
    for block in res["comparisons"].values():
        for ctrl, c in block["controls"].items():
            st = next(v for v in c.values() if isinstance(v, dict) and v.get("split") == "val_unseen" and
                      v.get("metric") == "SR" and v.get("headline"))
            if st["n"]:
                rows.append(("%s-%s" % (block["model"], ctrl), "%s minus\n%s" % (
                    block["row"], "\n".join(textwrap.wrap(c["row"], 48))), st))
    if not rows:
        return "no model and control share a seed with a val_unseen SR"
    fig, ax = plt.subplots(figsize=(11, 1.8 + 0.6 * len(rows)))
    for y, (gid, label, st) in enumerate(rows):
        draw_seeds(ax, y, st["differences"], st, gid, 0.15)
        if st["ci"]:
            ax.plot([st["U"]], [y], "<", ms=7, color="C3", gid="U " + gid,
                    label="U: the largest gain the data leave open (one-sided 95 %)")
        ax.text(1.01, y, "%+.2f" % st["mean"] + (" [%.2f, %.2f]\nU %.2f" % (*st["ci"], st["U"]) if st["ci"] else ""),
                transform=ax.get_yaxis_transform(), va="center", fontsize=8)
    ax.axvline(0, color="k", lw=0.8, gid="zero")
    for x in (-SMALLEST_EFFECT, SMALLEST_EFFECT):
        ax.axvline(x, ls=":", color="0.4", gid="smallest effect", label="±%g points: the smallest effect worth "
                   "reporting" % SMALLEST_EFFECT)
    ax.set_yticks(range(len(rows)), [r[1] for r in rows], fontsize=8)
    ax.set_ylim(len(rows) - 0.5, -0.5)  # the first row on top
    ax.grid(axis="x", color="0.9")
    measures = {st["measure"] for _, _, st in rows}
    ax.set_xlabel("val_unseen SR, model minus control, paired by seed (points): %s" % (
        "the mean of the last %d validations (the study's measure)" % LAST_K if measures == {MEASURES[1]}
        else " or ".join(sorted(measures))))
    handles = dict(zip(*ax.get_legend_handles_labels()[::-1]))  # one legend entry a label
    ax.legend(handles.values(), handles.keys(), fontsize=7, ncol=2, loc="upper center", bbox_to_anchor=(0.5, -0.16))
    ax.set_title(study_title(res, "mean [95 % interval] and U"), fontsize=8)
    return fig


def plot_episode(run, data_dir):
    """The paper's Figure 5: the RPA best checkpoint's first val_unseen success (NE < 3 m), else its first episode,
    on its scan's graph from above, the annotated path against the agent's; and that episode."""
    results = read(os.path.join(run, "eval", "rpa_best_val_unseen.results.json"), "results")
    if not results:
        return "no eval/rpa_best_val_unseen.results.json", None
    try:  # no R2R data here, or a scan or viewpoint missing: this plot is not run, the report still is
        data_dir = E.resolve_data_dir(data_dir)
        tasks = {str(t["path_id"]): t for t in E.load_tasks(data_dir, "val_unseen")}
        episodes = [(r, tasks[pid], int(k)) for r in results for pid, _, k in [r["instr_id"].rpartition("_")]
                    if pid in tasks and k.isdigit() and int(k) < len(tasks[pid]["instructions"])]
        if not episodes:
            return "no episode of the results file is in the val_unseen tasks", None
        world = E.World(data_dir, {t["scan"] for _, t, _ in episodes}, features="none")
        agents = [[world.vp(t["scan"], p[0]) for p in r["trajectory"]] for r, t, _ in episodes]  # global indices
        refs = [[world.vp(t["scan"], v) for v in t["path"]] for _, t, _ in episodes]
    except E.DataError as err:
        return str(err), None
    ne = [float(world.distance(a[-1], ref[-1])) for a, ref in zip(agents, refs)]
    i = next((i for i, d in enumerate(ne) if d < E.SUCCESS_M), 0)
    (r, t, k), sr = episodes[i], float(ne[i] < E.SUCCESS_M)
    xy, adj, _ = world.graph[t["scan"]]
    xy, agent, ref = xy[:, :2], world.local[agents[i]], world.local[refs[i]]  # from above; the scan's own indices
    fig, ax = plt.subplots(figsize=(8, 8))
    for a, b in zip(*np.nonzero(np.triu(adj))):
        ax.plot(*xy[[a, b]].T, color="0.85", lw=0.8)
    ax.plot(*xy[ref].T, "o-", color="C0", lw=3, label="annotated path (start: square)")
    ax.plot(*xy[agent].T, "o--", color="C1", lw=2, label="agent (RPA, best)")
    ax.plot(*xy[ref[0]], "s", color="C0", ms=12)
    ax.set(aspect="equal", xlabel="x (m)", ylabel="y (m)", title="%s, scan %s: NE %.2f m" % (
        r["instr_id"], t["scan"], ne[i]))
    ax.margins(0.15)
    ax.legend(fontsize=8)
    fig.suptitle(t["instructions"][k], fontsize=9, wrap=True)
    return fig, {"instr_id": r["instr_id"], "scan": t["scan"], "instruction": t["instructions"][k], "NE": ne[i],
                 "SR": sr, "why": "the first val_unseen episode the RPA best checkpoint completes successfully" if sr
                 else "the first val_unseen episode (the RPA best checkpoint succeeds on none)"}


def figures(runs, res, data_dir, out_dir):
    """{png name: (status, PNG bytes or None: none to write)} and the episode. A plot without data is a placeholder
    that says why, but in a record (out_dir holds record.json): its file, drawn from the run when it had the
    trajectories that the record leaves out (episode.png), is never replaced by one."""
    episode_fig, episode = plot_episode(runs[0]["run_dir"], data_dir)
    figs = {"envmodel_loss.png": plot_envmodel(runs), "val_sr.png": plot_val_sr(
        runs, res["val_max"], {s: random_sr(res, s) for s in SPLITS}),
            "episode.png": episode_fig}
    if len(runs) > 1:
        figs.update({"study.png": plot_study(res), "differences.png": plot_differences(res)})
    out, record = {}, os.path.isfile(os.path.join(out_dir, RECORD))
    for name, fig in figs.items():
        status = "not run: " + fig if isinstance(fig, str) else "ok"
        if isinstance(fig, str) and record:
            kept = os.path.isfile(os.path.join(out_dir, name))
            out[name] = (status + ("; the record's own %s is kept" % name if kept else NO_PLACEHOLDER), None)
            continue
        if isinstance(fig, str):
            fig = plt.figure(figsize=(6, 2.5))
            fig.text(0.5, 0.5, "%s\n%s" % (name, status), ha="center", va="center", wrap=True)
        buf = io.BytesIO()
        fig.tight_layout()
        fig.savefig(buf, format="png", dpi=100)
        plt.close(fig)
        out[name] = (status, buf.getvalue())
    return out, episode


# --- results.md: every number of ours by fmt (one metric) or stat_md (over seeds), every table by md_table


def fmt(v, col):
    """TL, NE: metres, two decimals. SR-like (fractions): percent, one decimal."""
    return "–" if v is None else "%.2f" % v if col in ("TL", "NE") else "%.1f" % (100 * v)


def stat_md(s, f, of):
    """s = {"mean", "std", "n"} over `of` seeds: the mean, ± the std, "(n of N seeds)" where some lack it, or "–"."""
    if not s or s["mean"] is None:
        return "–"
    return f(s["mean"]) + (" ± " + f(s["std"]) if s["std"] is not None else "") + (
        " (%d of %d seeds)" % (s["n"], of) if s["n"] is not None and s["n"] < of else "")


def md_table(head, align, rows):
    """The lines of a markdown table: head and each row a list of cells; align a letter a column, l or r."""
    line = lambda cells: "|" + "".join(" %s |" % c if c else " |" for c in cells)  # noqa: E731
    return [line(head), "|" + "".join("---|" if a == "l" else "---:|" for a in align)] + [line(r) for r in rows]


def iterations(its):
    its = [i for i in dict.fromkeys(its) if i]
    return " (iteration%s %s)" % ("s" * (len(its) > 1), ", ".join(map(str, its))) if its else ""


def table_md(table, checkpoints):
    """Table 1 or 2: each row's paper numbers, then ours (mean ± std over the seeds) at each checkpoint."""
    rows = []
    for row in table:
        rows.append([row["row"], "paper"] + [fmt(get(row["paper"], s, c), c) for s in SPLITS for c in COLUMNS])
        for variant, cells in row["ours"].items():
            label = "ours" if variant == "measured" else "ours, %s%s" % (variant, iterations(
                get(checkpoints, row["name"], "%s_iteration" % variant) or []))
            rows.append([row["row"], label] + ["not run" if cell["metrics"] is None else stat_md(
                {"mean": cell["metrics"].get(c), "std": cell["std"].get(c), "n": cell["n"].get(c)},
                lambda v, c=c: fmt(v, c), len(cell["per_seed"])) for cell in map(cells.get, SPLITS) for c in COLUMNS])
    head = ["model", "row"] + ["%s %s" % (s.replace("val_", ""), c) for s in SPLITS for c in COLUMNS]
    return md_table(head, "ll" + "r" * len(SPLITS) * len(COLUMNS), rows)


def signed(v, f="%+.2f"):
    return "–" if v is None else f % v


def paired_cells(st):
    """A paired_t entry's cells: each seed's difference (or why none), mean, sd, 95 % interval, U, TOST margin, test,
    verdict."""
    return [", ".join("seed %s %+.2f" % (p["seed"], d) for p, d in zip(st["pairs"], st["differences"])) or
            "; ".join(st.get("why_missing", [])) or "not run", signed(st["mean"]), signed(st["sd"], "%.2f"),
            "[%.2f, %.2f]" % tuple(st["ci"]) if st["ci"] else "–", signed(st["U"]), signed(st["tost_margin"], "%.2f"),
            st["test"] if st["n"] else "–", st["verdict"]]


def comparison_md(block, key):
    """A block of paired differences (comparison): its heading, what it holds and its headline, and its table."""
    hl, who = block["headline"], block["who"]
    rows = [[per["row"], st["split"], st["metric"], st["measure"] + " (headline)" * st["headline"]] + paired_cells(st)
            for per in block["controls"].values() for st in per.values()
            if isinstance(st, dict) and "measure" in st]  # its entries, not its row and sources
    headline = "**Headline: the %s**%s." % (hl["measure"], " (every seed's %s and controls have them)" % who if not hl[
        "lacking"] else ": the mean of the last %d validations is not there for every seed (%s%s)" % (
        LAST_K, hl["lacking"][0], ", and %d more" % (len(hl["lacking"]) - 1) if len(hl["lacking"]) > 1 else ""))
    if key == "lookahead":
        intro = "RPA minus each control, paired by seed, in points: SR by the two measures above, SPL of the last " \
            "checkpoints. %s The mean's 95 %% interval by Student's t over the seeds, mean ± t_{0.975, n-1} · sd / " \
            "√n; \"RPA ahead\" only when it lies above 0, \"RPA behind\" when below. Two one-sided tests (TOST), " \
            "each at 5 %%: **U**, the one-sided 95 %% upper bound mean + t_{0.95, n-1} · sd / √n, is the largest " \
            "gain of RPA over the control the data leave open; the **TOST equivalence margin** max(U, -L), L = mean " \
            "- t_{0.95, n-1} · sd / √n, is the smallest delta for which both one-sided tests reject |difference| " \
            ">= delta." % headline
    else:
        intro = "Beyond the paper. The variant (RPA with the progress look-ahead, `rpa_progress`) minus each of its " \
            "two controls, which have the same progress head and loss and change one thing (tau' = 0, " \
            "`rpa_progress_zeros`: no imagined rollouts; model-free RL, continued, `rl_cont_progress`: no " \
            "look-ahead), and minus the paper's RPA; paired by seed, in points, as above: SR by the two measures, " \
            "SPL of the last checkpoints, the 95 %% interval, U and the TOST margin. %s \"the variant ahead\" only " \
            "when the interval lies above 0." % headline
    head = ["%s minus" % ("RPA" if key == "lookahead" else "the variant"), "split", "metric", "measure", "each seed",
            "mean", "sd", "95 % interval", "U, one-sided 95 % upper bound (TOST)", "TOST equivalence margin", "test",
            "verdict"]
    return ["## " + block["title"], "", intro, "", *md_table(head, "lllllrrrrrll", rows)]


def oracles_md(res):
    """The oracles of each look-ahead that support/imagine.py analysed: the SR, SPL and NE of the learned look-ahead
    and of each oracle, each oracle minus the learned, paired by seed; and the progress look-ahead's gate."""
    if not res["oracles"]:
        return ["not run (no imagine_rpa/imagination.json or imagine_rpa_progress/imagination.json: train.sh runs "
                "`python -m support.imagine RUN/NAME/last.pt --split val_unseen` for NAME rpa and rpa_progress)."]
    n = len(res["seeds_of_runs"])
    fmts = {"SR": PCT, "SPL": PCT, "NE": F2}
    metrics, minus = [], []
    for name, o in res["oracles"].items():
        episodes = sorted({"%s %s" % (p["split"], p["episodes"]) for p in o["per_seed"] if "split" in p})
        metrics.append([o["row"], "learned look-ahead", "; ".join(episodes)] + [
            stat_md(o["learned"][k], fmts[k], n) for k in ORACLE_METRICS])
        for oracle, label in o["labels"].items():
            metrics.append([o["row"], "oracle %s: %s" % (oracle, label), ""] + [
                stat_md(o["oracles"][oracle][k], fmts[k], n) for k in ORACLE_METRICS])
            minus += [[o["row"], oracle, k] + paired_cells(o["minus_learned"][oracle][k]) for k in ORACLE_METRICS]
    g = res["gate"]
    gates = [[m["row"], ", ".join("seed %s %s" % (p["seed"], "–" if p["r"] is None else "%.3f" % p["r"]) +
                                  ("" if p["r"] is None else " (%s decisions)" % p["n"]) for p in m["per_seed"]),
              signed(m["mean"], "%.3f") + (" (%d of %d seeds)" % (m["n"], n) if m["n"] < n else ""),
              ", ".join("seed %s %s" % (p["seed"], p["verdict"]) for p in m["per_seed"]), m["verdict"]]
             for m in g["models"].values()]
    return [
        "support/imagine.py on each look-ahead's last checkpoint (`imagine_<name>/imagination.json`): the agent "
        "greedy with its learned look-ahead, and with the simulator's true next states in its look-ahead (oracles: "
        "analyses, not agents), each labelled by what it bounds (the labels of imagination.json). SR and SPL in "
        "percent, NE in metres; %s." % ("mean ± sd over the seeds" if n > 1 else "one seed"), "",
        *md_table(["model", "look-ahead", "episodes", "SR", "SPL", "NE"], "lllrrr", metrics), "",
        "Each oracle minus the learned look-ahead, paired by seed: SR and SPL in points, NE in metres; the mean's 95 "
        "% interval by Student's t over the seeds, U and the TOST margin as above.", "",
        *md_table(["model", "oracle minus learned", "metric", "each seed", "mean", "sd", "95 % interval",
                   "U, one-sided 95 % upper bound (TOST)", "TOST equivalence margin", "test", "verdict"],
                  "llllrrrrrll", minus), "",
        "**The gate** of the progress look-ahead: where forward is available, the Pearson r of the first imagined "
        "forward reward with the true one (imagination.json's forward_first_step), at least GATE = %g to pass; the "
        "variant's (RPA, progress look-ahead) is the gate, RPA's environment model beside it for comparison." % (
            g["threshold"]), "",
        *md_table(["model", "r, each seed", "r, mean", "each seed", "gate (mean r >= %g)" % g["threshold"]],
                  "llrll", gates)]


def numpy_md(nc):
    """The NumPy check: its status over the seeds, then each checkpoint's (best and last); why the last's was not
    run where a record made before it says so."""
    why = sorted({p["last"]["why"] for p in nc["per_seed"] if p["last"].get("why")})
    lines = [{
        "equal": "NumPy metrics equal PyTorch (every metric within %g on %s) for each checkpoint checked." % (
            NUMPY_TOL, " and ".join(SPLITS)),
        "differ": "**FAIL: NumPy metrics or trajectories differ from PyTorch's** (results.json, numpy_check).",
        "not run": "not run (no eval/numpy_rpa_best_*.metrics.json or eval/numpy_rpa_last_*.metrics.json)."}.get(
        nc["status"], nc["status"]), ""]
    for w, st in nc["checkpoints"].items():
        text = "**differ**" if st == "differ" else st if st != "not run" else "not run (%s)" % (
            "; ".join(why) if w == "last" and why else "no eval/numpy_rpa_%s_*.metrics.json" % w)
        lines.append("- %s checkpoint: %s" % (w, text))
    ties = [(one["seed"], w, s, t) for one in nc["per_seed"] for w, splits in (("best", one.get("splits", {})), (
        "last", one.get("last", {}).get("splits", {}))) for s, v in splits.items() if isinstance(v, dict)
        for t in v.get("ties", [])]
    lines += ["- a tie (support/parity.py: where the trajectories part, NumPy's logit of its action minus that of "
              "PyTorch's is %.3g, within %g): seed %s, %s checkpoint, %s, episode %s, step %s, NumPy %s, PyTorch %s"
              % (t["gap"], TIE_TOL, "unknown" if seed is None else seed, w, s, t["instr_id"], t["step"], t["numpy"],
                 " or ".join(t["pytorch"] or ["none"])) for seed, w, s, t in ties]
    return lines


def render(res):
    """results.md; what each row and table means is in docs/results.md, "The report"."""
    nc, n, ep, wall = res["numpy_check"], len(res["seeds_of_runs"]), res["episode"], res["wall"]["train_sh_seconds"]
    seed_list, seed_word = ", ".join(map(str, res["seeds"])) or "unknown", "seed" + "s" * (len(res["seeds"]) > 1)
    measures = []  # each policy's SR by the two measures; where no seed has the second, why
    for m in res["last_k"]["models"].values():
        cells = [stat_md(m[s][w], PCT, n) if m[s][w]["n"] else "not run" if w == MEASURES[0] else "; ".join(sorted(
            {p["why"] for p in m[s]["per_seed"] if p["why"]})) for s in SPLITS for w in MEASURES]
        windows = dict.fromkeys(", ".join(map(str, p["iterations"])) for s in SPLITS for p in m[s]["per_seed"]
                                if p["SR"] is not None)  # each seed's iterations, each once
        measures.append([m["row"]] + cells + ["; ".join(windows) or "–"])
    shares, behaviour = [md_table(["model", "split"] + [h for _, h, _ in cols], "ll" + "r" * len(cols), [
        [name, s] + ["not run" if not sm or key == "SR_shuffled" and not sm[key]["n"] else stat_md(sm[key], f, n)
                     for key, _, f in cols]
        for name, splits in res["diagnostics"].items() for s in SPLITS for sm in [splits[s]["summary"]]])
        for cols in (SHARES, BEHAVIOUR)]
    env = []
    for row, st in res["envmodel"]["summary"].items():
        exact = not st["ratio"]["n"] and all(st[c]["n"] for c in ("model", "mean_state", "copy_state"))
        ratio = st["ratio"]["mean"]
        env.append(["all" if row == "overall" else row] + [stat_md(st[c], F4, n) for c in ("model", "mean_state",
                                                                                          "copy_state")] + [
            "– (a baseline is exact)" if exact else stat_md(st["ratio"], F2, n),
            "–" if ratio is None else "met" if ratio <= ENVMODEL_TARGET else "not met",
            "–" if st["n"]["mean"] is None else "%d" % round(st["n"]["mean"])])
    stages = [[name + " (not finished)" * (not st["done"]), "%d" % st["iterations"],
               "not measured" if st["seconds"] is None else "%d s" % st["seconds"]]
              for name, st in res["wall"]["stages"].items()]
    lines = ["# Results: %s preset, %s features, %s %s" % (res["preset"], res["features"] or "unknown", seed_word,
                                                           seed_list), ""]
    if nc["status"] == "differ":
        lines += ["**FAIL: the NumPy inference of the RPA model does not reproduce the PyTorch metrics or "
                  "trajectories** (see the NumPy check below).", ""]
    lines += [
        "- **Features:** %s" % res["feature_note"],
        "- **Preset:** %s; **%s:** %s; **commit:** %s; **this report:** `%s`" % (
            res["preset"], seed_word, seed_list, res["commit"], res["command"]),
        "- **Machine** (machines.txt): %s" % "; ".join("seed %s: %s" % (m["seed"], ", then ".join(dict.fromkeys(
            line.split(" ", 1)[-1] for line in m["invocations"])) or "not recorded") for m in res["machines"]),
        "- Greedy decoding on every instruction (%s). **last**: the checkpoint at the end of training, the main "
        "result; **best**: the highest val_unseen SR of the validations%s, optimistic there." % (
            ", ".join("%s %s" % (s, res["episodes"].get(s, "?")) for s in SPLITS),
            " (on the first %d instructions)" % res["val_max"] if res["val_max"] else ""),
        "- Each cell of ours: %s. TL and NE in metres, SR, OSR, SPL and nDTW in percent; \"–\": no number; \"not "
        "run\": no file. What each row means: docs/results.md, \"The report\"." % (
            "mean ± sample sd (ddof=1) over the seeds; each seed's value in results.json" if n > 1 else
            "one seed's measurement"),
        "", "## Table 1: comparison with the baselines (the paper's Table 1)", "",
        *table_md(res["table1"], res["checkpoints"]),
        "", "## Table 2: reward shaping (the paper's Table 2)", "",
        *(table_md(res["table2"], res["checkpoints"]) if res["table2"] else
          ["not run (train with `ABLATION=1 bash train.sh`)."]),
        "", "## Two measures: the last checkpoint and the last %d validations" % LAST_K, "",
        "Each policy's SR in percent by two measures, %s: its **last checkpoint** (Table 1's \"ours, last\", every "
        "instruction) and the mean of its **last %d validations** (the study's measure, fixed before the runs: every "
        "50 iterations over each stage's last 150 on the cpu preset; validations on %s), where its log.jsonl has "
        "them: %d validations evenly spaced up to the stage's last iteration, closer than those before them "
        "(`--val-last-k`). \"n/a (validated every N iterations)\": a log without that dense end, whose far-apart "
        "validations are not averaged." % (
            "mean ± sd over the seeds" if n > 1 else "one seed", LAST_K,
            "the first %d instructions" % res["val_max"] if res["val_max"] else "every instruction", LAST_K), "",
        *md_table(["model"] + ["%s SR, %s" % (s.replace("val_", ""), w) for s in SPLITS for w in MEASURES] + [
            "the last %d validations' iterations" % LAST_K], "lrrrrl", measures),
        *(line for key in COMPARISONS for line in ["", *(comparison_md(res["comparisons"][key], key) if key in res[
            "comparisons"] else ["## " + COMPARISONS[key][0], "", "not run (no %s stage)." % COMPARISONS[key][1]])]),
        "", "## The oracles of the look-ahead (support/imagine.py)", "", *oracles_md(res),
        "", "## Diagnostics of the trained policies", "",
        "Last checkpoints, actions read from their trajectories. Share of each action, percent:", "", *shares,
        "", "Behaviour:", "", *behaviour,
        "", "## Environment model: next-state MSE against two trivial predictors", "",
        "val_unseen, last validation%s; the target: at most %g of the better trivial predictor." % (
            iterations([p.get("iteration") for p in res["envmodel"]["per_seed"]]), ENVMODEL_TARGET), "",
        *(md_table(["transitions", "model", "mean next state", "copy of current state", "model / min(baselines)",
                    "target <= %g" % ENVMODEL_TARGET, "n"], "lrrrrlr", env) if env else
          ["not run (no validation in envmodel/log.jsonl)."]),
        "", "## NumPy inference (infer_numpy.py) of the RPA best and last checkpoints", "", *numpy_md(nc),
        "", "## Wall time", "", "train.sh: %s." % ("not measured" if wall is None else "%d s" % wall), "",
        *md_table(["stage", "iterations", "wall"], "lrr", stages), "", "## Plots", ""]
    for name, status in res["plots"].items():
        what = PLOTS[name]
        lines += ["- %s, `%s`: %s" % (what, name, status)]
        if name == "episode.png" and ep:
            lines += ["  %s%s: %s (scan %s), NE %.2f m, %s." % (ep["why"], " (seed %s)" % res["seeds_of_runs"][0] * (
                n > 1), ep["instr_id"], ep["scan"], ep["NE"], "success" if ep["SR"] else "failure")]
        if not status.endswith(NO_PLACEHOLDER):  # else there is no file to show
            lines += ["", "  ![%s](%s)" % (what, name)]
        lines += [""]
    if res["missing"]:
        lines += ["## Cells without a measurement", "", *("- " + m for m in res["missing"]), ""]
    return "\n".join(lines)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else list(argv)
    p = E.ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="run", help="run directories of train.sh: one, or the seeds of one")
    p.add_argument("--out", help="the report's folder (default: the run, or the runs' name without -sN); neither "
                   "another run folder or record nor in one")
    p.add_argument("--wall", type=E.bounded(float, 0), help="wall seconds of the train.sh invocation")
    p.add_argument("--commit", help="the commit to name (default: git describe --always --dirty)")
    p.add_argument("--data-dir", help="R2R data for the episode plot (default: $R2R_DATA, else ./data/r2r)")
    p.add_argument("--strict", action="store_true", help="exit 2 when a cell of ours has no measurement")
    p.add_argument("--record", metavar="DIR", help="write no report: copy the one run's metrics, logs and done.json "
                   "files into the new folder DIR with record.json (its checkpoints' configs, the NumPy check, the "
                   "actions read from its trajectories), a record small enough for git that the report reads as a run")
    args = p.parse_args(argv)
    if args.record and len(args.runs) > 1:
        p.error("--record: name one run directory")
    try:  # everything is read, checked and drawn before the first file is written
        if args.record:
            write_record(args.runs[0], args.record)
            print(json.dumps({"record": args.record}))
            return 0
        runs, out = read_runs(args.runs, args.out, ("results.md", "results.json", *(
            n for n in PLOTS if n not in OVER_SEEDS or len(args.runs) > 1)))
        res = collect(runs, args.wall, args.commit, "python -m support.report " + shlex.join(argv))
        pngs, episode = figures(runs, res, args.data_dir, out)
        # the runs as the report's folder reaches them, so that a committed report names no machine's root
        res.update(run_dirs=[os.path.relpath(d, out) for d in res["run_dirs"]],
                   plots={k: status for k, (status, _) in pngs.items()}, episode=episode)
        md = render(res).encode()
        for name, (_, data) in pngs.items():
            if data is not None:
                E.atomic_save(os.path.join(out, name), lambda f, data=data: f.write(data))
        E.write_json(os.path.join(out, "results.json"), res)
        E.atomic_save(os.path.join(out, "results.md"), lambda f: f.write(md))
        print(json.dumps({"results": os.path.join(out, "results.md"), "missing": len(res["missing"]),
                          "numpy": res["numpy_check"]["status"], "plots": res["plots"]}))
        sys.stdout.flush()  # here, not at exit: a reader that has gone (| head) is answered by cli_exit
    except (E.DataError, KeyboardInterrupt, BrokenPipeError) as err:
        return E.cli_exit(err)
    if res["numpy_check"]["status"] == "differ":
        print("FAIL: the NumPy inference of the RPA model does not reproduce the PyTorch metrics or trajectories: "
              + json.dumps([{"seed": one["seed"], "best": one["splits"], "last": one["last"]["splits"]}
                            for one in res["numpy_check"]["per_seed"]]), file=sys.stderr)
        return 1
    if args.strict and res["missing"]:
        print("error: %d cells have no measurement, e.g. %s" % (len(res["missing"]), res["missing"][0]),
              file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())

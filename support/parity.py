"""Where infer_numpy.py's trajectories part from PyTorch's: the step and NumPy's logits there, for the NumPy check.

    python -m support.parity RUN/rpa/last.npz --split val_seen --pytorch RUN/eval/rpa_last_val_seen.results.json \\
        --numpy RUN/eval/numpy_rpa_last_val_seen.results.json > RUN/eval/numpy_rpa_last_val_seen.parity.json

train.sh runs it after the NumPy inference of each checkpoint and split. For each episode whose two trajectories
differ, it replays the NumPy policy on that episode's evaluation batch (the same --batch and --limit as
infer_numpy.py: a batch's rows are computed together, so a row's rounding is the batch's) and finds the first step
whose NumPy action does not give PyTorch's next pose. There it writes NumPy's logits, its action, the actions that
give PyTorch's pose, and the gap: NumPy's best logit minus the best of those. A gap within float32 rounding is a
tie that the two implementations broke apart; the report counts such an episode as equal (support/report.py,
TIE_TOL; docs/numpy.md, "Ties"). The comparison (JSON) goes to stdout or --out, a one-line summary to stderr.
Pure NumPy, as infer_numpy.py: no torch. Exit 0; 2 on bad input (one line).
"""
import json
import os
import sys

import numpy as np

import env_r2r as E
import infer_numpy as N


NUMPY_TOL = 1e-9  # the NumPy check, infer_numpy.py against PyTorch: each metric and pose within this, absolute


def is_episode(r):
    """{"instr_id": str, "trajectory": [[viewpoint, heading, elevation], ...]}, the start pose first."""
    poses = r.get("trajectory") if isinstance(r, dict) else None
    return isinstance(poses, list) and isinstance(r.get("instr_id"), str) and len(poses) > 0 and all(
        isinstance(p, list) and len(p) == 3 and isinstance(p[0], str) and all(map(E.is_number, p[1:])) for p in poses)


def same_trajectory(a, b):
    """Two trajectories the same: pose by pose, the viewpoint equal and the angles within NUMPY_TOL."""
    return len(a) == len(b) and all(p[0] == q[0] and all(abs(x - y) <= NUMPY_TOL for x, y in zip(p[1:], q[1:]))
                                    for p, q in zip(a, b))


def trajectories(path):
    """{instr_id: poses} of a results file (the official format, each trajectory the start and a pose per action)."""
    x = E.read_json(path)
    E.need(isinstance(x, list) and all(is_episode(r) and len(r["trajectory"]) >= 2 for r in x),
           "%s is not a results file (a list of {instr_id, trajectory}, the start and a pose per action)" % path)
    return {r["instr_id"]: r["trajectory"] for r in x}


def parting(world, logits, actions, states, row, theirs, max_steps):
    """The first step where NumPy's action (actions[k, row]) does not give `theirs`' next pose, from the states the
    NumPy rollout passed through (states[k] = (vp, view) arrays before step k): {step, numpy, pytorch, logits, gap},
    pytorch the actions that give their pose from NumPy's state (stop only where theirs ends there), gap NumPy's
    logit of its action minus the best of theirs (None where no action gives it); None if NumPy's actions give
    their every pose."""
    for k in range(len(actions)):
        vp, view = (x[row] for x in states[k])
        mine, after = actions[k, row], [world.pose(*divmod(int(n), E.N_VIEWS))  # the pose after each action
                                        for n in world.transition[vp * E.N_VIEWS + view]]
        ends = k + 2 == len(theirs)  # theirs has no pose after this one: it stopped here, or reached max_steps
        cand = [a for a in range(N.A) if same_trajectory(after[a:a + 1], theirs[k + 1:k + 2])
                and (a != E.STOP or ends) and (a == E.STOP or not ends or k + 1 >= max_steps)]
        if mine not in cand:
            gap = float(logits[k, row, mine] - logits[k, row, cand].max()) if cand else None
            return {"step": k, "numpy": E.ACTIONS[mine], "pytorch": [E.ACTIONS[a] for a in cand],
                    "logits": logits[k, row].tolist(), "gap": gap}
        if ends:
            return None
    return None


def compare(params, cfg, world, episodes, pytorch, numpy_, batch_size, limit=0):
    """{"episodes": N, "differ": [{instr_id, step, numpy, pytorch, logits, gap}, ...]} over the episodes whose
    trajectories differ, each replayed in its evaluation batch (infer_numpy.evaluate's batches)."""
    episodes = episodes.first(limit)
    ids = episodes.instr_ids
    E.need(set(pytorch) == set(numpy_) == set(ids), "the two results files and the split's first %d episodes hold "
           "different instructions: are they of this --split and --limit?" % len(ids))
    differ = [i for i, iid in enumerate(ids) if not same_trajectory(pytorch[iid], numpy_[iid])]
    env, out = E.R2RBatch(world, episodes, batch_size, max_steps=cfg["max_steps"]), []
    for b0 in sorted({i // batch_size * batch_size for i in differ}):
        logits, actions = N.rollout(params, cfg, env, env.reset(np.arange(b0, min(b0 + batch_size, len(ids)))))
        mine = {r["instr_id"]: r["trajectory"] for r in env.trajectories()}
        for i in (i for i in differ if b0 <= i < b0 + batch_size):
            E.need(same_trajectory(mine[ids[i]], numpy_[ids[i]]),
                   "episode %s: this export's NumPy trajectory is not the NumPy results file's (another export, "
                   "--batch or --limit?)" % ids[i])
            part = parting(world, logits, actions, env.history, i - b0, pytorch[ids[i]], cfg["max_steps"])
            out.append({"instr_id": ids[i], **(part or {"step": None, "gap": None})})
    return {"episodes": len(ids), "differ": out}


def main(argv=None):
    p = E.ArgParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model", help="the export that infer_numpy.py ran (`python rpa.py export CKPT OUT.npz`)")
    p.add_argument("--split", required=True, help="the split of both results files")
    p.add_argument("--pytorch", required=True, help="rpa.py eval's results file of the same checkpoint and split")
    p.add_argument("--numpy", required=True, help="infer_numpy.py's results file")
    p.add_argument("--out", help="write the comparison (JSON) here; without it, on stdout (train.sh's stage)")
    p.add_argument("--batch", type=E.bounded(int, 1), default=100, help="infer_numpy.py's --batch (default 100)")
    p.add_argument("--limit", type=E.bounded(int, 0), default=0, help="infer_numpy.py's --limit (0: all)")
    p.add_argument("--data-dir", default="", help="R2R data (default: $R2R_DATA, else ./data/r2r)")
    args = p.parse_args(argv)
    try:
        params, meta = N.load_export(args.model)
        cfg, data_dir = meta["config"], E.resolve_data_dir(args.data_dir or None)
        E.check_output(args.out, [args.model, args.pytorch, args.numpy, *E.inputs_of(data_dir, [cfg["features"]])])
        pytorch, numpy_ = trajectories(args.pytorch), trajectories(args.numpy)
        world, episodes, _ = E.load(data_dir, args.split, cfg["features"], meta["vocab"], E.progress)
        res = dict(compare(params, cfg, world, episodes, pytorch, numpy_, args.batch, args.limit), split=args.split)
        E.write_json(args.out, res) if args.out else print(json.dumps(res), flush=True)
        gaps = [d["gap"] for d in res["differ"]]
        print("%s %s: %d of %d trajectories differ%s" % (os.path.basename(args.model), args.split, len(gaps),
              res["episodes"], "; NumPy's logit gaps where they part: " + ", ".join(
                  "none" if g is None else "%.3g" % g for g in gaps) if gaps else ""), file=sys.stderr, flush=True)
    except (E.DataError, KeyboardInterrupt, BrokenPipeError) as err:
        return E.cli_exit(err)
    return 0


if __name__ == "__main__":
    sys.exit(main())

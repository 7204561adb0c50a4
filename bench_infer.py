"""infer_numpy.py against rpa.py (PyTorch, CPU) on the same weights: speed and memory, or full-split parity.

    python bench_infer.py            # episodes/s of both on val_unseen (cpu preset RPA model, random weights,
                                     # batch 100), interleaved batch by batch; peak RSS of the NumPy CLI
    OMP_NUM_THREADS=1 python bench_infer.py   # the same with one thread each (torch and OpenBLAS read it)
    python bench_infer.py --no-cli   # without the CLI run (time and peak memory of infer_numpy.py alone)
    python bench_infer.py --parity   # every episode of val_seen and val_unseen, one smoke RPA model with
                                     # random weights: same actions, identical metrics, max logit difference

The last line printed is one JSON object. Needs torch (this file, not infer_numpy.py) and $R2R_DATA.
Shape legend as rpa.py: B batch, T steps, A actions.
"""
import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np
import torch

import env_r2r as E
import export_format as X
import util as U
import infer_numpy as N
import rpa
import runs

ROOT = os.path.dirname(os.path.abspath(__file__))
# Runs a script with torch blocked, then prints its peak resident set (Linux VmHWM, else ru_maxrss) to stderr.
PEAK_RSS = """import json, resource, runpy, sys
sys.modules["torch"] = None
sys.argv = sys.argv[1:]
code = 0
try:
    runpy.run_path(sys.argv[0], run_name="__main__")
except SystemExit as e:
    code = e.code
try:
    kb = int(next(l.split()[1] for l in open("/proc/self/status") if l.startswith("VmHWM")))
except OSError:
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"peak_rss_kb": kb}), file=sys.stderr)
sys.exit(code)
"""


def random_agent(vocab, feature_dim, preset="smoke", phase="rpa", seed=0, spread=1.0, stop_bias=0.0, **overrides):
    """An agent with torch's default initialisation under seed, and its checkpoint dict for runs.export.

    spread scales every weight matrix and stop_bias is added to the final layer's stop logit, so that a
    random agent's logits differ between episodes and some episodes stop early (default init acts nearly
    the same everywhere, which would make a weak parity test). overrides: other Config fields.
    """
    cfg = rpa.make_config(preset, **overrides)
    torch.manual_seed(seed)
    model = rpa.Agent(len(vocab), feature_dim, cfg, rpa=phase == "rpa").eval()
    with torch.no_grad():
        if cfg.predictor_residual and phase == "rpa":  # its last layer starts at zero: draw it, so parity tests it
            torch.nn.init.normal_(model.predictor.fc3.weight, std=0.05)
        for name, p in model.named_parameters():
            if name.endswith("weight"):
                p.mul_(spread)
        (model.predictor.fc3 if phase == "rpa" else model.policy.head.fc2).bias[E.STOP] += stop_bias
    ckpt = dict(phase=phase, model=model.state_dict(), config=dataclasses.asdict(cfg), vocab=list(vocab),
                feature_dim=feature_dim, iteration=0)
    return model, ckpt


def exported(ckpt, path):
    """runs.export, then infer_numpy.load: (params, meta)."""
    runs.export(ckpt, path)
    return X.load(path)


def compare(model, params, meta, world, episodes, batch_size=100, idx=None):
    """rpa.rollout (greedy) and infer_numpy.rollout on the same episodes, batch by batch.

    Returns the per-step logits of both (T, B, A) per batch, and a summary: episodes, steps, episodes whose
    actions are all the same, the max logit difference, whether the results and the metrics are identical.
    """
    model.eval()
    idx = np.arange(len(episodes)) if idx is None else np.asarray(idx)
    env = E.R2RBatch(world, episodes, batch_size, max_steps=meta["config"]["max_steps"])
    res_t, res_n, pairs = [], [], []
    same = steps = 0
    diff = 0.0
    for s in range(0, len(idx), batch_size):
        b = idx[s: s + batch_size]
        with torch.no_grad():
            roll = rpa.rollout(model, env, env.reset(b), "greedy", "cpu")
        res_t += env.trajectories()
        logits, actions = N.rollout(params, meta["config"], env, env.reset(b))
        res_n += env.trajectories()
        lt, at, active = roll["logits"].numpy(), roll["actions"].numpy(), roll["active"].numpy() > 0  # (T, B, A), (T, B)
        T = min(len(lt), len(logits))
        diff = max(diff, float(np.abs(lt[:T] - logits[:T])[active[:T]].max()))  # NumPy computes running episodes only
        pad = lambda a: np.pad(a, ((0, max(len(at), len(actions)) - len(a)), (0, 0)), constant_values=E.STOP)  # noqa: E731
        same += int((pad(at) == pad(actions)).all(0).sum())  # after its stop an episode's action is stop
        steps += int(active.sum())
        pairs.append((lt, logits, at, actions, active))
    summary = {"episodes": len(idx), "steps": steps, "same_actions": same, "max_logit_diff": diff,
               "same_results": res_t == res_n}
    if len(idx) == len(episodes):
        m_t, m_n = E.score(world, episodes, res_t)[0], E.score(world, episodes, res_n)[0]
        summary.update(same_metrics=m_t == m_n, metrics_torch=m_t, metrics_numpy=m_n)
    return pairs, summary


def parity(data_dir, seed=2):
    """The full-split check: one smoke RPA model, random weights, every episode of val_seen and val_unseen."""
    world, eps, vocab = runs.load_splits(rpa.make_config("smoke", data_dir=data_dir or ""), ["val_seen", "val_unseen"])
    model, ckpt = random_agent(vocab, world.feature_dim, "smoke", "rpa", seed, spread=3.0, stop_bias=1.0)
    with tempfile.TemporaryDirectory() as d:
        params, meta = exported(ckpt, os.path.join(d, "model.npz"))
    out = {}
    for split in ("val_seen", "val_unseen"):
        t0 = time.time()
        pairs, summary = compare(model, params, meta, world, eps[split], 100)
        acts = np.concatenate([a[act] for _, _, a, _, act in pairs])
        summary.update(actions_taken=np.bincount(acts, minlength=E.N_ACTIONS).tolist(), seconds=round(time.time() - t0, 1))
        out[split] = summary
        print("%s: %d episodes, %d steps; same actions on %d; max |logit diff| %.3g; results identical %s, "
              "metrics identical %s; actions taken (left right up down forward stop) %s"
              % (split, summary["episodes"], summary["steps"], summary["same_actions"], summary["max_logit_diff"],
                 summary["same_results"], summary["same_metrics"], summary["actions_taken"]))
    return out


def speed(data_dir, split="val_unseen", batch=100, seed=0, cli=True, ckpt_path=""):
    """Episodes per second of rpa.py and infer_numpy.py on one cpu-preset RPA model (random weights, or the
    trained checkpoint ckpt_path: a trained agent's episodes run longer).

    Both decode the same batches, alternating which goes first, so that background load falls on both
    alike; each side's time is its reset, rollout and trajectories, as rpa.evaluate does per batch. Also
    the ratio of their CPU seconds, which other jobs on the machine disturb less (with one thread each it
    is the speed ratio of an idle machine; with more it compares work, not speed). cli: also time the
    NumPy CLI alone and read its peak memory.
    """
    cfg = rpa.make_config("cpu", data_dir=data_dir or "")
    world, eps, vocab = runs.load_splits(cfg, [split])
    ep = eps[split]
    if ckpt_path:
        ckpt = runs.load_checkpoint(ckpt_path, rpa.Config, ("rpa",), vocab, world.feature_dim)
        model = rpa.agent_from_checkpoint(ckpt, ckpt_path).eval()
    else:
        model, ckpt = random_agent(vocab, world.feature_dim, "cpu", "rpa", seed)
    tmp = tempfile.mkdtemp()
    path = os.path.join(tmp, "rpa_cpu.npz")
    params, meta = exported(ckpt, path)
    env = E.R2RBatch(world, ep, batch, max_steps=cfg.max_steps)
    times, cpu, per_batch = {"torch": 0.0, "numpy": 0.0}, {"torch": 0.0, "numpy": 0.0}, []  # per_batch: torch / numpy
    results, running = {"torch": [], "numpy": []}, []

    def run(side, b):
        t0, c0 = time.perf_counter(), time.process_time()
        obs = env.reset(b)
        if side == "torch":
            with torch.no_grad():
                rpa.rollout(model, env, obs, "greedy", "cpu")
        else:
            N.rollout(params, meta["config"], env, obs)
        results[side] += env.trajectories()
        times[side] += time.perf_counter() - t0
        cpu[side] += time.process_time() - c0
        running.append((np.sum(env.active), np.size(env.active)))  # rows of episodes still running, rows computed

    for k, s in enumerate(range(0, len(ep), batch)):
        b = np.arange(s, min(s + batch, len(ep)))
        before = dict(times)
        for side in (("torch", "numpy") if k % 2 == 0 else ("numpy", "torch")):
            run(side, b)
        per_batch.append((times["torch"] - before["torch"]) / (times["numpy"] - before["numpy"]))
        print("\rbatch %d/%d  torch %.1f s  numpy %.1f s" % (k + 1, -(-len(ep) // batch), times["torch"], times["numpy"]),
              end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    eps_s = {k: len(ep) / v for k, v in times.items()}
    # Peak memory of the NumPy CLI alone, torch made unimportable, read inside the child as VmHWM: the
    # child's ru_maxrss (and RUSAGE_CHILDREN here) would count this process's pages, which fork copies.
    env_vars = dict(os.environ, **({"R2R_DATA": data_dir} if data_dir else {}))
    t0 = time.perf_counter()
    if cli:
        cli = subprocess.run([sys.executable, "-c", PEAK_RSS, os.path.join(ROOT, "infer_numpy.py"), path, "--split",
                              split, "--batch", str(batch)], capture_output=True, text=True, env=env_vars)
        if cli.returncode != 0:
            raise U.DataError("infer_numpy.py failed: %s" % cli.stderr.strip().splitlines()[-1:])
    cli_s = time.perf_counter() - t0
    m_torch = E.score(world, ep, results["torch"])[0]
    blas = next((os.environ[k] for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS") if os.environ.get(k)), "default")
    out = {"split": split, "episodes": len(ep), "batch": batch, "preset": "cpu", "torch_threads": torch.get_num_threads(),
           "numpy_blas_threads": blas, "weights": ckpt_path or "random",
           "torch_eps": round(eps_s["torch"], 2), "numpy_eps": round(eps_s["numpy"], 2),
           "ratio": round(eps_s["numpy"] / eps_s["torch"], 3), "cpu_ratio": round(cpu["torch"] / cpu["numpy"], 3),
           "batch_ratio_min_median_max": [round(float(f(per_batch)), 2) for f in (np.min, np.median, np.max)],
           "same_results": results["torch"] == results["numpy"], "running_rows": round(float(np.divide(*np.sum(running, 0))), 3),
           }
    if cli:
        out.update(cli_seconds=round(cli_s, 1), cli_same_metrics=json.loads(cli.stdout.splitlines()[-1]) == m_torch,
                   numpy_peak_rss_mb=round(json.loads(cli.stderr.strip().splitlines()[-1])["peak_rss_kb"] / 1024, 1))
    print("%s, %d episodes, batch %d, RPA model: %s" % (split, len(ep), batch, ckpt_path or "cpu preset, random weights"))
    print("  PyTorch (CPU, %d threads)  %.2f episodes/s" % (out["torch_threads"], out["torch_eps"]))
    print("  NumPy (BLAS threads: %s)   %.2f episodes/s  (%.2fx PyTorch; per batch min / median / max %s)"
          % (blas, out["numpy_eps"], out["ratio"], " / ".join(map(str, out["batch_ratio_min_median_max"]))))
    print("  CPU seconds, PyTorch / NumPy: %.2fx; same trajectories: %s; episodes still running in %.0f %% of the rows "
          "PyTorch computes (NumPy computes only those)" % (out["cpu_ratio"], out["same_results"], 100 * out["running_rows"]))
    if cli:
        print("  NumPy CLI alone: %.1f s, peak resident memory %.0f MB; metrics identical to PyTorch's: %s"
              % (cli_s, out["numpy_peak_rss_mb"], out["cli_same_metrics"]))
    os.unlink(path)
    os.rmdir(tmp)
    return out


def main(argv=None):
    p = U.ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--parity", action="store_true", help="full-split parity instead of speed")
    p.add_argument("--split", default="val_unseen", help="speed: the split")
    p.add_argument("--batch", type=U.bounded(int, 1, 10000), default=100)
    p.add_argument("--seed", type=U.bounded(int, 0, 2 ** 32 - 1), default=None,
                   help="the random weights' seed (parity 2, speed 0)")
    p.add_argument("--data-dir", default="")
    p.add_argument("--no-cli", action="store_true", help="speed: leave out the NumPy CLI run (its time and memory)")
    p.add_argument("--ckpt", default="", help="speed: a trained RPA checkpoint of the cpu preset instead of random weights")
    args = p.parse_args(argv)
    try:
        if args.parity:
            out = parity(args.data_dir, 2 if args.seed is None else args.seed)
        else:
            out = speed(args.data_dir, args.split, args.batch, 0 if args.seed is None else args.seed, not args.no_cli, args.ckpt)
    except U.DataError as err:
        print("error: %s" % err, file=sys.stderr)
        return 2
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())

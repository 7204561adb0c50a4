"""The benchmarks, one command with three parts; each prints a table and, last, one JSON line of its figures.

    python -m support.bench train --preset cpu [--iters 5] [--plain] [--against TREE --rounds 2]
        seconds per xe, rl and rpa iteration side by side, where the time goes, and each iteration's matmul
        work in GFLOP against its float32 floor (that work at this machine's best matmul rate)
    python -m support.bench sim [--seconds 3] [--against TREE]
        agent steps per second of env_r2r.R2RBatch (batch 100, teacher actions, geometry features)
    python -m support.bench infer [--parity] [--no-cli] [--ckpt CKPT]
        infer_numpy.py against rpa.py (PyTorch, CPU) on the same weights: episodes/s of both on val_unseen (cpu
        preset RPA model, random weights, batch 100), interleaved batch by batch, and the peak memory of the
        NumPy command; or, --parity, every episode of val_seen and val_unseen on one smoke RPA model with random
        weights: same actions, identical metrics, max logit difference. OMP_NUM_THREADS=1 for one thread each.

--against TREE runs the same part of another checkout (a git worktree of an older commit), alternating with this
one in subprocesses, and prints this / TREE per figure. Needs $R2R_DATA (or --data-dir). Shape legend as rpa.py.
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
import infer_numpy as N
import rpa
from support import runs as R

BENCH_PARTS = ("encoder", "simulator", "decoder_steps", "backward", "optimizer")


def bench(cfg, iters=5, log=None, plain=False):
    """Seconds per training iteration of xe, rl and rpa on one preset, measured side by side (interleaved,
    median of `iters` after a warm-up), on train episodes and random weights, with where the time goes (the
    language encoder, the simulator, the rest of the forward pass: the decoder steps, the backward pass, the
    optimizer step); the iteration's matmul work in GFLOP and its float32 floor, the seconds that work takes
    at this machine's matmul rate; and greedy evaluation of val_unseen per phase. The environment model is
    untrained: speed does not depend on its weights. With plain, each phase is also timed with the plain forms of
    the speed-only forms (LanguageEncoder.fast and RecurrentPolicy.fast off), interleaved with the others:
    <phase>_plain."""
    device = R.pick_device(cfg)
    world, eps, vocab = R.load_splits(cfg, ["train", "val_unseen"], log=log)
    env = E.R2RBatch(world, eps["train"], cfg.batch_size, seed=cfg.seed, max_steps=cfg.max_steps)
    torch.manual_seed(cfg.seed)
    phases = [p + form for p in ("xe", "rl", "rpa") for form in ("", "_plain")[:1 + plain]]
    models = {p: rpa.Agent(len(vocab), world.feature_dim, cfg, rpa=p.startswith("rpa")).to(device) for p in phases}
    for p, model in models.items():
        model.encoder.fast = model.policy.fast = not p.endswith("_plain")
    opts = {p: torch.optim.Adam([q for q in m.parameters() if q.requires_grad], lr=cfg.lr) for p, m in models.items()}
    spent = {}

    def timed(name, f):
        def call(*a):
            t0 = time.perf_counter()
            out = f(*a)
            spent[name] = spent.get(name, 0.0) + time.perf_counter() - t0
            return out
        return call

    def iteration(phase, it):
        model = models[phase]
        model.train()
        spent.clear()
        t0 = time.perf_counter()
        roll = rpa.rollout(model, env, env.reset(), cfg.feedback if phase.startswith("xe") else "sample", device)
        loss, _ = rpa.losses(cfg, roll, it, rl=not phase.startswith("xe"), model=model)
        t1 = time.perf_counter()
        opts[phase].zero_grad()
        loss.backward()
        t2 = time.perf_counter()
        opts[phase].step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        t3 = time.perf_counter()
        return [t3 - t0, spent["encoder"], spent["simulator"],
                t1 - t0 - spent["encoder"] - spent["simulator"], t2 - t1, t3 - t2]

    env.reset, env.step = timed("simulator", env.reset), timed("simulator", env.step)
    for model in models.values():
        model.encoder.forward = timed("encoder", model.encoder.forward)
    times = {p: [] for p in models}
    for it in range(iters + 1):
        for phase in models:
            t = iteration(phase, it)
            if it > 0:  # the first round warms up
                times[phase].append(t)
    out = {}
    for phase, t in times.items():
        med = np.median(t, 0)
        out["s_per_iter_%s" % phase] = float(med[0])
        out.update({"%s_%s" % (phase, k): float(v) for k, v in zip(BENCH_PARTS, med[1:])})
    out["rpa_over_rl"] = out["s_per_iter_rpa"] / out["s_per_iter_rl"]
    for phase in ("xe", "rl", "rpa") if plain else ():
        out["fast_over_plain_%s" % phase] = out["s_per_iter_%s" % phase] / out["s_per_iter_%s_plain" % phase]
    # The float32 floor: one more iteration per phase with its matmuls counted, at this machine's best float32
    # matmul rate (of the look-ahead's largest shape, (B J, 2H) x (2H, H), and a square 1024 one): an iteration
    # cannot run faster than its floor.
    out["matmul_gflop_per_s"] = max(matmul_rate(cfg.batch_size * cfg.J, 2 * cfg.hidden, cfg.hidden, device),
                                    matmul_rate(1024, 1024, 1024, device))
    for phase, model in models.items():
        out["gflop_%s" % phase] = iteration_flops(lambda: iteration(phase, iters + 1), model.encoder.lstm) / 1e9
        out["floor_s_%s" % phase] = out["gflop_%s" % phase] / out["matmul_gflop_per_s"]
        out["over_floor_%s" % phase] = out["s_per_iter_%s" % phase] / out["floor_s_%s" % phase]
    out["rpa_over_rl_gflop"] = out["gflop_rpa"] / out["gflop_rl"]
    for phase in ("rl", "rpa"):
        t0 = time.perf_counter()
        rpa.evaluate(models[phase], world, eps["val_unseen"], 100, device)
        out["eval_val_unseen_s_%s" % phase] = time.perf_counter() - t0
    return out


def iteration_flops(step, lstm):
    """Floating-point operations of the matmuls in step(): torch's FlopCounterMode counts mm, addmm and bmm
    (nn.LSTMCell runs as those); the language encoder's nn.LSTM runs as one oneDNN / cuDNN kernel that it does
    not see, so that is added here: 2 x 4 H (E + H) per row and time step forward, twice that backward."""
    from torch.utils.flop_counter import FlopCounterMode
    lstm_flops = []

    def count(module, inputs, _):
        rows, steps, e = inputs[0].shape
        lstm_flops.append(3 * 2 * rows * steps * 4 * module.hidden_size * (e + module.hidden_size))

    hook = lstm.register_forward_hook(count)
    with FlopCounterMode(display=False) as counter:
        step()
    hook.remove()
    return counter.get_total_flops() + sum(lstm_flops)


def matmul_rate(m, k, n, device, seconds=0.5):
    """GFLOP/s of float32 (m, k) x (k, n) matmuls on device, run for about `seconds` after a warm-up."""
    a, b = torch.randn(m, k, device=device), torch.randn(k, n, device=device)
    for _ in range(3):
        a @ b
    reps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for _ in range(10):
            a @ b
        if device.type == "cuda":
            torch.cuda.synchronize()
        reps += 10
    return 2 * m * k * n * reps / (time.perf_counter() - t0) / 1e9



def teacher_steps(env, seconds):
    """Whole batches under teacher actions for about `seconds`: (agent steps, seconds taken)."""
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        obs = env.reset()
        while not obs["ended"].all():
            steps += int((~obs["ended"]).sum())  # one agent step per episode still running
            obs = env.step(obs["teacher"])
    return steps, time.perf_counter() - t0


def sim(data_dir, batch=100, seconds=3.0, cache_dir=None, log=None):
    """Agent steps per second of R2RBatch on the train episodes (teacher actions, geometry features)."""
    world, ep, _ = E.load(data_dir, "train", cache_dir=cache_dir, log=log)
    steps, secs = teacher_steps(E.R2RBatch(world, ep, batch, seed=0), seconds)
    return steps / secs


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the project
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
    """An agent with torch's default initialisation under seed, and its checkpoint dict for R.export.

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
    """R.export, then infer_numpy.load: (params, meta)."""
    R.export(ckpt, path)
    return N.load_export(path)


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
    world, eps, vocab = R.load_splits(rpa.make_config("smoke", data_dir=data_dir or ""), ["val_seen", "val_unseen"])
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
    world, eps, vocab = R.load_splits(cfg, [split])
    ep = eps[split]
    if ckpt_path:
        ckpt = R.load_checkpoint(ckpt_path, rpa.Config, ("rpa",), vocab, world.feature_dim)
        model = rpa.agent_from_checkpoint(ckpt, ckpt_path).eval()
    else:
        model, ckpt = random_agent(vocab, world.feature_dim, "cpu", "rpa", seed)
    tmp = tempfile.TemporaryDirectory(prefix=E.TMP_PREFIX)  # removed on every exit, an error or Ctrl-C too
    path = os.path.join(tmp.name, "rpa_cpu.npz")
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
        E.progress("\rbatch %d/%d  torch %.1f s  numpy %.1f s" % (k + 1, -(-len(ep) // batch), times["torch"],
                                                                  times["numpy"]))
    E.progress("\n")
    eps_s = {k: len(ep) / v for k, v in times.items()}
    # Peak memory of the NumPy CLI alone, torch made unimportable, read inside the child as VmHWM: the
    # child's ru_maxrss (and RUSAGE_CHILDREN here) would count this process's pages, which fork copies.
    env_vars = dict(os.environ, **({"R2R_DATA": data_dir} if data_dir else {}))
    t0 = time.perf_counter()
    if cli:
        cli = subprocess.run([sys.executable, "-c", PEAK_RSS, os.path.join(ROOT, "infer_numpy.py"), path, "--split",
                              split, "--batch", str(batch)], capture_output=True, text=True, env=env_vars)
        if cli.returncode != 0:
            why = (cli.stderr.strip().splitlines() or ["exit %d" % cli.returncode])[-1]  # naming the export, not its path
            raise E.DataError("infer_numpy.py failed: %s" % why.replace(path, "the export").replace("error: ", "", 1))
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
    tmp.cleanup()
    return out


def bench_against(flags, against, rounds):
    """`python -m support.bench FLAGS` of this checkout and of the checkout `against` (an older commit, say),
    alternating for `rounds` rounds in subprocesses with the same flags and threads, so that a slow spell of a
    shared machine hits both. A checkout from before support/ existed runs its own benchmark of the same part
    (`rpa.py bench`, `env_r2r.py bench`, `bench_infer.py`). Each run's last line is a JSON object of figures.
    Prints and returns {figure: {"against", "this", "ratio"}}: the medians over the rounds of every number both
    print, and this / against."""
    trees = {"this": ROOT, "against": os.path.abspath(against)}
    old_layout = {"train": ["rpa.py", "bench"], "sim": ["env_r2r.py", "bench"], "infer": ["bench_infer.py"]}

    def command(tree):
        if os.path.isfile(os.path.join(tree, "support", "bench.py")):
            return ["-m", "support.bench", *flags]
        part = next(f for f in flags if f in old_layout)  # the flags before the part are the simulator's
        return old_layout[part] + [f for f in flags if f != part]
    if not os.path.isdir(trees["against"]) or not any(
            os.path.isfile(os.path.join(trees["against"], f)) for f in ("support/bench.py", "rpa.py")):
        raise E.DataError("--against %s: not a checkout of this project" % against)
    runs = {name: [] for name in trees}
    for r in range(rounds):
        for name, tree in trees.items():
            E.progress("\r[bench] round %d/%d: %s   " % (r + 1, rounds, tree))
            p = subprocess.run([sys.executable, *command(tree)], capture_output=True, text=True, cwd=tree)
            try:
                if p.returncode:
                    raise ValueError("exit %d" % p.returncode)
                runs[name].append(dict(json.loads(p.stdout.strip().splitlines()[-1])))
            except (IndexError, ValueError, TypeError):
                why = (p.stderr.strip().splitlines() or ["no figures printed"])[-1]
                raise E.DataError("--against: %s in %s failed: %s" % (" ".join(command(tree)), tree, why)) from None
    E.progress("\n")
    print("%d round(s), medians: this checkout (%s) against %s" % (rounds, trees["this"], trees["against"]))
    print("| figure | against | this | this / against |\n|---|---:|---:|---:|")
    res = {}
    for key in (k for k, v in runs["this"][0].items() if E.is_number(v) and E.is_number(runs["against"][0].get(k))):
        old, new = (float(np.median([run[key] for run in runs[name]])) for name in ("against", "this"))
        res[key] = {"against": old, "this": new, "ratio": new / old if old else float("nan")}
        print("| %s | %.3f | %.3f | %.2fx |" % (key, old, new, res[key]["ratio"]))
    return res


def train_main(args):
    """`bench train`: print the figures as a table, and as JSON on the last line (what --against compares)."""
    if args.against:
        flags = ["--data-dir", args.data_dir] * bool(args.data_dir) + ["train", "--preset", args.preset, "--iters",
                                                                      str(args.iters), "--device", args.device]
        flags += ["--traj-hidden", str(args.traj_hidden)] * (args.traj_hidden is not None) + ["--plain"] * args.plain
        print(json.dumps(bench_against(flags, args.against, args.rounds)))
        return
    over = {} if args.traj_hidden is None else {"traj_hidden": args.traj_hidden}
    cfg = rpa.make_config(args.preset, device=args.device, data_dir=args.data_dir, **over)
    res = bench(cfg, args.iters, log=E.progress, plain=args.plain)
    print("%s preset on %s (%d torch threads): s/iteration xe %.3f, rl %.3f, rpa %.3f; rpa / rl = %.2fx; "
          "val_unseen eval %.1f s (rl), %.1f s (rpa)" % (
              args.preset, R.pick_device(cfg), torch.get_num_threads(), res["s_per_iter_xe"],
              res["s_per_iter_rl"], res["s_per_iter_rpa"], res["rpa_over_rl"], res["eval_val_unseen_s_rl"],
              res["eval_val_unseen_s_rpa"]))
    print("| phase | s/iteration | %s | GFLOP | float32 floor (s) | iteration / floor |\n|---|%s" % (
        " | ".join(BENCH_PARTS), "---:|" * (len(BENCH_PARTS) + 4)))
    for phase in (p for p in ("xe", "xe_plain", "rl", "rl_plain", "rpa", "rpa_plain") if "gflop_" + p in res):
        print("| %s | %.3f | %s | %.2f | %.3f | %.2fx |" % (phase, res["s_per_iter_" + phase], " | ".join(
            "%.3f" % res["%s_%s" % (phase, k)] for k in BENCH_PARTS), res["gflop_" + phase],
            res["floor_s_" + phase], res["over_floor_" + phase]))
    print("float32 floor: the iteration's matmul work at this machine's best float32 matmul rate, %.0f GFLOP/s; "
          "rpa / rl in GFLOP = %.2fx" % (res["matmul_gflop_per_s"], res["rpa_over_rl_gflop"]))
    if args.plain:
        print("the speed-only forms against their plain forms (LanguageEncoder.fast, RecurrentPolicy.fast), whole "
              "iterations: %s" % ", ".join("%s %.2fx" % (p, res["fast_over_plain_" + p]) for p in ("xe", "rl", "rpa")))
    print(json.dumps(res))


def sim_main(args):
    """`bench sim`: agent steps per second of the simulator."""
    if args.against:
        flags = ["--data-dir", args.data_dir] * bool(args.data_dir) + ["sim", "--seconds", str(args.seconds)]
        print(json.dumps(bench_against(flags, args.against, args.rounds)))
        return
    sps = sim(args.data_dir or None, seconds=args.seconds, log=E.progress)
    print("%.0f agent steps per second (batch 100, teacher actions, geometry features)" % sps)
    print(json.dumps({"steps_per_s": round(sps)}))


def infer_main(args):
    """`bench infer`: infer_numpy.py against rpa.py, speed or full-split parity."""
    if args.parity:
        out = parity(args.data_dir, 2 if args.seed is None else args.seed)
    else:
        out = speed(args.data_dir, args.split, args.batch, 0 if args.seed is None else args.seed, not args.no_cli,
                    args.ckpt)
    print(json.dumps(out))


def main(argv=None):
    p = E.ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", default="", help="R2R data (default: $R2R_DATA, else ./data/r2r)")
    sub = p.add_subparsers(dest="part", required=True, parser_class=E.ArgParser)
    t = sub.add_parser("train", help="seconds per xe / rl / rpa iteration side by side, and val_unseen eval time")
    t.add_argument("--preset", default="cpu")
    t.add_argument("--iters", type=E.bounded(int, 1), default=5, help="timed iterations per phase (after one warm-up)")
    t.add_argument("--traj-hidden", type=E.bounded(int, 1), help="trajectory encoder size (default: the preset's)")
    t.add_argument("--device", default="auto")
    t.add_argument("--plain", action="store_true", help="also time each phase with the plain forms of the speed-only "
                   "forms (LanguageEncoder.fast, RecurrentPolicy.fast off), interleaved, and print fast / plain")
    s = sub.add_parser("sim", help="batched simulator steps per second (batch 100, teacher actions)")
    s.add_argument("--seconds", type=E.bounded(float, 0.1), default=3.0)
    for q in (t, s):
        q.add_argument("--against", metavar="TREE", help="also time TREE's benchmark of the same part (e.g. a git "
                       "worktree of an older commit), alternating with this one, and print this / TREE per figure")
        q.add_argument("--rounds", type=E.bounded(int, 1), default=2, help="--against: runs of each tree (medians)")
    i = sub.add_parser("infer", help="infer_numpy.py against rpa.py: episodes/s and memory, or --parity")
    i.add_argument("--parity", action="store_true", help="full-split parity instead of speed")
    i.add_argument("--split", default="val_unseen", help="speed: the split")
    i.add_argument("--batch", type=E.bounded(int, 1, 10000), default=100)
    i.add_argument("--seed", type=E.bounded(int, 0, 2 ** 32 - 1), default=None,
                   help="the random weights' seed (parity 2, speed 0)")
    i.add_argument("--no-cli", action="store_true", help="speed: leave out the NumPy CLI run (its time and memory)")
    i.add_argument("--ckpt", default="", help="speed: a trained RPA checkpoint of the cpu preset instead of random "
                   "weights")
    args = p.parse_args(argv)
    try:
        {"train": train_main, "sim": sim_main, "infer": infer_main}[args.part](args)
        sys.stdout.flush()
    except (E.DataError, KeyboardInterrupt, BrokenPipeError) as err:
        return E.cli_exit(err)
    return 0


if __name__ == "__main__":
    sys.exit(main())

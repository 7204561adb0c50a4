"""The speed of rpa.py's training: seconds per xe, rl and rpa iteration side by side, where the time goes, and
each iteration's matmul work in GFLOP against its float32 floor (that work at this machine's best matmul rate).

    python rpa.py bench --preset cpu [--iters 5] [--traj-hidden 256] [--against TREE --rounds 2]
"""
import json
import time

import numpy as np
import torch

import env_r2r as E
import rpa
import runs as R
import util as U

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
        loss, _ = rpa.losses(cfg, roll, it, rl=not phase.startswith("xe"))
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


def main(args):
    """`rpa.py bench`: print the figures as a table, and as JSON on the last line (what --against compares)."""
    if args.against:
        flags = ["bench", "--preset", args.preset, "--iters", str(args.iters), "--device", args.device]
        flags += ["--data-dir", args.data_dir] * bool(args.data_dir)
        flags += ["--traj-hidden", str(args.traj_hidden)] * (args.traj_hidden is not None) + ["--plain"] * args.plain
        print(json.dumps(U.bench_against("rpa.py", flags, args.against, args.rounds)))
        return
    over = {} if args.traj_hidden is None else {"traj_hidden": args.traj_hidden}
    cfg = rpa.make_config(args.preset, device=args.device, data_dir=args.data_dir, **over)
    res = bench(cfg, args.iters, log=U.progress, plain=args.plain)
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

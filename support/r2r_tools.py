"""The simulator's command line (env_r2r.py holds the simulator): the baseline agents of the original R2R code
(shortest, random, stop, teacher), which double as sanity checks; scoring a results file; the teacher's statistics;
the feature cache; and the download of the data.

    python -m support.r2r_tools eval --agent shortest --split val_unseen
    python -m support.r2r_tools score results.json --split val_unseen
    python -m support.r2r_tools teacher --split train
    python -m support.r2r_tools features
    python -m support.r2r_tools download --dest data/r2r
"""
import argparse
import hashlib
import json
import os
import re
import sys
import time

import numpy as np

from env_r2r import (ArgParser, DataError, FORWARD, HEADING_STEP, R2RBatch, RIGHT, SPLITS, STOP, SUCCESS_M, World,
                     atomic_save, bounded, check_connectivity, check_output,
                     check_tasks, cli_exit, inputs_of, load, metrics_table, progress, read_json, resolve_data_dir,
                     score, teacher_toward, write_json)

R2R_BASE = "https://storage.googleapis.com/bringmeaspoon/R2Rdata"
CONNECTIVITY_BASE = "https://raw.githubusercontent.com/peteanderson80/Matterport3DSimulator/master/connectivity"
SHA256 = {
    "R2R_train.json": "e7333a78386e12a72219a5b55a1d8dfb87e45b63408c060b2d44c66a5e12c523",
    "R2R_val_seen.json": "b9fa5a68e28e289de5e078a770660aa166d88c73fca9e0ee4a19f5168aac1343",
    "R2R_val_unseen.json": "e12fb134dd14a4617d27cdaab560d9029b4bee5b3c740645de49dfb9e2ff585a",
    "R2R_test.json": "f7e28b527ab7fd209010439b327269c18d315888c68ecc81486ef20d58046f10",
    "connectivity/scans.txt": "a09a1f19b6facc68dfb240110b4ff2183bd2b5a5af61badbdcd234319ccd3c39",
}


def run_agent(env, agent, idx, seed=0):
    """Roll out a baseline over episodes idx in batches; returns the results list."""
    rng = np.random.default_rng(seed)
    results = []
    for s in range(0, len(idx), env.batch_size):
        obs = env.reset(idx[s: s + env.batch_size])
        if agent == "shortest":
            results += shortest_trajectories(env)
            continue
        turns = rng.integers(-11, 1, size=len(env.idx))  # random: turn right 0..11 times, then forward x5
        while not obs["ended"].all():
            if agent == "stop":
                a = np.full(len(env.idx), STOP)
            elif agent == "teacher":
                a = obs["teacher"]
            else:
                a = np.where(turns >= 5, STOP, np.where((turns < 0) | ~obs["can_forward"], RIGHT, FORWARD))
                turns = turns + ((turns < 0) | obs["can_forward"])
            obs = env.step(a)
        results += env.trajectories()
    return results


def shortest_trajectories(env):
    """The original ShortestAgent: it moves to any navigable location, so it follows the shortest path."""
    out = []
    w = env.world
    for b, e in enumerate(env.idx):
        vp, goal = env.episodes.start[e], env.episodes.goal[e]
        heading = float((env.view[b] % 12) * HEADING_STEP)
        traj = [[w.vp_ids[vp], heading, 0.0]]
        while vp != goal:
            vp = int(w.next_hop(np.array([vp]), np.array([goal]))[0])
            traj.append([w.vp_ids[vp], heading, 0.0])
        out.append({"instr_id": env.episodes.instr_ids[e], "trajectory": traj})
    return out


def all_scans(data_dir):
    """The scan ids that connectivity/scans.txt lists (90 for the full data): World(d, all_scans(d))."""
    with open(os.path.join(data_dir, "connectivity", "scans.txt")) as f:
        return f.read().split()


def teacher_action(world, vp, view, goal):
    """The teacher's action of a batch, by its definition: (B,). Stop at the goal, and where no path leads to it. Any
    world with pos and next_hop will do; World.teacher looks the same actions up in a table built with teacher_toward
    (tests/test_simulator.py checks the two agree)."""
    hop = world.next_hop(vp, goal)  # (B,)
    toward = teacher_toward(world.pos[hop] - world.pos[vp], view)  # (B,)
    return np.where((vp == goal) | (hop < 0), STOP, toward)


def teacher_stats(world, episodes, max_steps=20, cap=300):
    """How the shortest-path teacher fares under the simulator's forward semantics, over every episode.

    Forward goes to navigable location 1, not always the teacher's next hop, so the teacher can take
    detours and, rarely, loop; the rollout is cut at `cap` actions and an episode not at its goal by then
    counts as not reaching it. Returns fractions of episodes: reach_20 (at the goal after at most max_steps
    actions), reach_any (within cap), SR_20 (NE < 3 m after max_steps actions, what a max_steps episode
    scores), mean_actions (actions up to and including the stop, over the episodes that reach the goal),
    and forward_off_path (fraction of the teacher's forward steps that land off its next hop).
    """
    if any(len(p) < 2 for p in episodes.paths):
        raise DataError("the teacher needs goals, which this split does not have")
    env = R2RBatch(world, episodes, len(episodes), max_steps=cap)
    obs = env.reset(np.arange(len(episodes)))
    arrive = np.where(env.vp == env.goal, 0, -1)  # (E,) actions taken when first at the goal
    forward = off_path = 0
    while not obs["ended"].all():
        a, vp = obs["teacher"], env.vp
        go = (a == FORWARD) & ~obs["ended"]
        hop = world.next_hop(vp, env.goal)
        obs = env.step(a)
        forward += int(go.sum())
        off_path += int((go & (env.vp != hop)).sum())
        arrive = np.where((arrive < 0) & (env.vp == env.goal), env.t, arrive)
    vp_20 = env.history[min(max_steps, len(env.history) - 1)][0]
    reached = arrive >= 0
    return {
        "episodes": len(episodes),
        "reach_20": float(np.mean(reached & (arrive <= max_steps))),
        "reach_any": float(np.mean(reached)),
        "mean_actions": float(np.mean(arrive[reached] + 1)) if reached.any() else float("nan"),
        "SR_20": float(np.mean(world.distance(vp_20, env.goal) < SUCCESS_M)),
        "forward_off_path": off_path / max(forward, 1),
    }


def download(dest, r2r_base=R2R_BASE, connectivity_base=CONNECTIVITY_BASE, log=None):
    """Fetch the four R2R task files and the connectivity graphs into dest, checked, each written atomically.

    Every file is checked before it is written (sha256 where known, else its JSON structure), so a
    damaged download leaves no file behind; scans.txt, which resolve_data_dir takes as the mark of a
    complete data directory, is written last.
    """
    import http.client
    import urllib.request

    log = log or progress
    root = os.path.abspath(dest)

    def fetch(url, rel, check):
        out = os.path.abspath(os.path.join(root, rel))
        if os.path.commonpath([out, root]) != root:
            raise DataError("refusing to write %s outside %s" % (rel, dest))
        try:
            with urllib.request.urlopen(url, timeout=60) as r:
                data = r.read()
        except (OSError, ValueError, http.client.HTTPException) as e:
            raise DataError("download of %s failed: %s" % (url, e)) from None
        want = SHA256.get(rel)
        if want and hashlib.sha256(data).hexdigest() != want:
            raise DataError("%s: sha256 mismatch, the download is damaged; %s not written" % (url, rel))
        try:
            check(data)
        except (ValueError, DataError) as e:
            raise DataError("%s: %s; %s not written" % (url, e, rel)) from None
        return out, data

    def save(out, data):
        atomic_save(out, lambda f: f.write(data))

    for split in SPLITS:
        name = "R2R_%s.json" % split
        log(name + "\n")
        save(*fetch("%s/%s" % (r2r_base, name), name, lambda b: check_tasks(json.loads(b), name)))

    def check_scans(b):
        ids = b.decode().split()
        odd = [x for x in ids if not re.fullmatch(r"[A-Za-z0-9]+", x)]
        if not ids or odd:
            raise DataError("scans.txt names an odd scan id %r" % (odd or [""])[0])

    scans_txt = fetch(connectivity_base + "/scans.txt", "connectivity/scans.txt", check_scans)
    scans = scans_txt[1].decode().split()
    for k, scan in enumerate(scans):
        log("\rconnectivity %d/%d" % (k + 1, len(scans)))
        rel = "connectivity/%s_connectivity.json" % scan
        save(*fetch("%s/%s_connectivity.json" % (connectivity_base, scan), rel,
                    lambda b: check_connectivity(json.loads(b), rel)))
    log("\n")
    save(*scans_txt)


def main(argv=None):
    p = ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-dir", help="R2R data (default: $R2R_DATA, else ./data/r2r)")
    p.add_argument("--cache-dir", help="feature cache (default: $R2R_CACHE, else <data-dir>/features)")
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=ArgParser)
    e = sub.add_parser("eval", help="run a baseline agent and score it")
    e.add_argument("--agent", choices=["shortest", "random", "stop", "teacher"], default="shortest")
    e.add_argument("--split", default="val_unseen")
    e.add_argument("--out", help="write the results JSON here")
    e.add_argument("--seed", type=bounded(int, 0, 2 ** 32 - 1), default=0)  # what NumPy's seeding takes
    e.add_argument("--max-steps", type=bounded(int, 1), default=None,
                   help="default 20 (random agent: 30, as the original)")
    s = sub.add_parser("score", help="score a results JSON with the official metrics")
    s.add_argument("results")
    s.add_argument("--split", default="val_unseen")
    t = sub.add_parser("teacher", help="how often the shortest-path teacher reaches the goal")
    t.add_argument("--split", default="train")
    t.add_argument("--cap", type=bounded(int, 1), default=300,
                   help="actions after which an episode counts as not reaching")
    sub.add_parser("features", help="load all scans of connectivity/scans.txt, computing missing features")
    d = sub.add_parser("download", help="fetch the R2R task files and connectivity graphs")
    d.add_argument("--dest", default=os.path.join("data", "r2r"))
    d.add_argument("--r2r-base", default=R2R_BASE)
    d.add_argument("--connectivity-base", default=CONNECTIVITY_BASE)
    args = p.parse_args(argv)
    kw = {"cache_dir": args.cache_dir, "log": progress}
    try:
        if args.cmd == "download":
            check_output(os.path.join(args.dest, "connectivity", "scans.txt"), own=args.dest)  # it fills the data folder
            download(args.dest, args.r2r_base, args.connectivity_base, log=progress)
            print(json.dumps({"dest": args.dest}))
        elif args.cmd == "features":
            t0 = time.perf_counter()
            data_dir = resolve_data_dir(args.data_dir)
            world = World(data_dir, all_scans(data_dir), **kw)
            dt = time.perf_counter() - t0
            progress("%d scans, %d viewpoints, features (G, V, F) = %s in %.1f s\n"
                     % (len(world.scans), len(world.vp_ids), world.feats.shape, dt))
            print(json.dumps({"scans": len(world.scans), "viewpoints": len(world.vp_ids), "seconds": round(dt, 2)}))
        elif args.cmd == "teacher":
            world, ep, _ = load(args.data_dir, args.split, features="none")
            st = teacher_stats(world, ep, cap=args.cap)
            print("teacher on %s (%d episodes): reaches the goal within 20 actions %.1f %%, within %d %.1f %%, "
                  "mean %.1f actions; SR after 20 actions %.1f %%; %.1f %% of forward steps leave its path"
                  % (args.split, st["episodes"], 100 * st["reach_20"], args.cap, 100 * st["reach_any"],
                     st["mean_actions"], 100 * st["SR_20"], 100 * st["forward_off_path"]))
            print(json.dumps(st))
        elif args.cmd == "eval":
            data_dir = resolve_data_dir(args.data_dir)  # its task files, graphs, scans.txt and feature cache
            check_output(args.out, inputs_of(data_dir, cache_dir=args.cache_dir))
            world, ep, _ = load(args.data_dir, args.split, **kw)
            max_steps = args.max_steps or (30 if args.agent == "random" else 20)
            env = R2RBatch(world, ep, 100, seed=args.seed, max_steps=max_steps)
            goals = all(len(x) > 1 for x in ep.paths)
            if not goals and args.agent in ("shortest", "teacher"):
                raise DataError("the %s agent needs goals, which split %s does not have" % (args.agent, args.split))
            results = run_agent(env, args.agent, np.arange(len(ep)), seed=args.seed)
            m = score(world, ep, results)[0] if goals else None  # test: results for the server, no score
            if args.out:
                write_json(args.out, results)
            if m is None:
                print(json.dumps({"instructions": len(ep), "out": args.out}))
            else:
                print(metrics_table({"%s %s" % (args.agent, args.split): m}))
                print(json.dumps(m))
        elif args.cmd == "score":
            world, ep, _ = load(args.data_dir, args.split, features="none")
            if not os.path.isfile(args.results):
                raise DataError("cannot read results %s: no such file" % args.results)
            try:
                results = read_json(args.results)
            except DataError as err:
                raise DataError("cannot read results (%s)" % err) from None
            if not isinstance(results, list):
                raise DataError("results %s: expected a JSON list" % args.results)
            m, _ = score(world, ep, results)
            print(metrics_table({os.path.basename(args.results): m}))
            print(json.dumps(m))
        sys.stdout.flush()  # here, not at exit: a reader that has gone (| head) is answered by cli_exit
    except (DataError, KeyboardInterrupt, BrokenPipeError) as err:
        return cli_exit(err)
    return 0


if __name__ == "__main__":
    sys.exit(main())

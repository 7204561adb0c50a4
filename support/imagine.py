"""What RPA's look-ahead imagines, against what the simulator gives (Sec. 3.3, Figure 2(b), Algorithm 1 lines 12-13).

Two analyses of an RPA checkpoint, over the greedy decisions of a split (val_unseen by default):

  imagination: at every decision, the J rollouts of depth M that the look-ahead imagines with the environment
    model, beside what the simulator gives for the same actions (the actions the look-ahead chose on its imagined
    states, replayed from the true state): the imagined reward r' against the true r = D(s) - D(s') (Eq. 10), the
    imagined next state s' against the true one, mean_F (s' - s)^2, beside copying s_t (predicting that nothing
    changes). Per depth, over all decisions: the Pearson correlation of r' with r and the mean errors.
  oracles: the agent's look-ahead fed the simulator's true next states instead of the environment model's, all
    else unchanged (same rollouts, policy, trajectory encoder, action predictor), with three kinds of reward
    (ORACLES), each labelled by what it bounds. Analyses, not agents: they read the simulator, which our features
    make exact for any pose. Pathdreamer (Koh et al., 2021) measured a ground-truth look-ahead so.
      goal_distance: true rewards D(s) - D(s'): it reads the episode's goal, so it bounds a look-ahead that knows
        the goal distance, not a better environment model;
      true_states: the agent's own imagined rewards (the environment model's f_reward, or with Config.progress the
        progress head's) on the true states: goal-free, what a perfect transition model would give;
      other_goal: rewards toward another episode's goal in the same building: a negative control, a goal-distance
        signal that is wrong for the instruction.

The picture shows one decision: imagined against true rewards and the next-state errors per rollout and depth,
the action probabilities with the agent's tau' and with tau' = 0, and the per-depth reward correlation.

    python -m support.imagine runs/cpu/rpa/best.pt --out-dir runs/cpu/imagine      # imagination.png, imagination.json

Shape legend as rpa.py: B batch, H hidden, F state features, J look-ahead rollouts, M look-ahead depth,
A actions, N decisions. A state index z = vp * N_VIEWS + view (env_r2r.World).
"""
import argparse
import collections
import copy
import dataclasses
import io
import os
import sys

import matplotlib
import numpy as np
import torch

import env_r2r as E
import rpa
from support import runs as R

matplotlib.use("Agg")  # no display needed
import matplotlib.pyplot as plt  # noqa: E402

A = E.N_ACTIONS
ORACLES = {  # the oracles' names and labels (an analysis, not an agent: each reads the simulator)
    "goal_distance": "true states + true rewards (reads the goal)",
    "true_states": "true states + the agent's own rewards (goal-free)",
    "other_goal": "true states + another episode's goal (negative control)",
}


# ----------------------------------------------------------------------------------------------------------
# The look-ahead's rollouts, with the environment model's dynamics or the simulator's


def true_step(world, z, goal, a):
    """One step of the simulator from the state indices z (B, 1 or J) under the actions a (B, J), goals (B, 1):
    the next indices (B, J), their features s_{t+1} (B, J, F) and the rewards r_t = D(s_t) - D(s_{t+1}) (Eq. 10)."""
    z1 = world.transition[z, a]  # (B, J)
    D = lambda z: world.dist_flat[world.pair(z // E.N_VIEWS, goal)]  # noqa: E731  metres to the goal
    return z1, world.feats[z1 // E.N_VIEWS, z1 % E.N_VIEWS], (D(z) - D(z1)).astype(np.float32)


def simulated(world, z, goal, actions):
    """What the simulator gives along the actions (B, J, M) from the state indices z (B, 1): states (B, J, M, F)
    and rewards (B, J, M). An imagined stop ends nothing: the next action moves on from where it stopped, as in
    the look-ahead."""
    states, rewards = [], []
    for d in range(actions.shape[2]):
        z, s1, r = true_step(world, z, goal, actions[:, :, d])  # (B, J), (B, J, F), (B, J)
        states.append(s1)
        rewards.append(r)
    return np.stack(states, 2), np.stack(rewards, 2)


def simulator(env, device, goals, reward=None):
    """The simulator as LookAhead.imagine's step (s, a) -> (s', r'): it carries each rollout's pose itself, from
    env's current viewpoints and views, and ignores the imagined s it is given but for reward(s, a), which gives
    r' in place of the true reward toward goals (B,) when given."""
    z = (env.vp * E.N_VIEWS + env.view)[:, None]  # (B, 1)

    def step(s, a):
        nonlocal z
        z, s1, r = true_step(env.world, z, goals[:, None], a.cpu().numpy())  # (B, J), (B, J, F), (B, J)
        return (torch.as_tensor(s1, dtype=torch.float32, device=device),
                torch.as_tensor(r, device=device) if reward is None else reward(s, a))
    return step


def other_goals(episodes):
    """For each episode, the goal of another episode in the same building with another goal (the next such one in
    the episodes' order, cyclically), for the negative control; its own where the building has no other goal."""
    out = episodes.goal.copy()
    for scan in set(episodes.scans):
        idx = np.flatnonzero(np.array(episodes.scans) == scan)
        for k, i in enumerate(idx):
            later = [j for j in np.roll(idx, -k - 1) if episodes.goal[j] != episodes.goal[i]]
            out[i] = episodes.goal[later[0]] if later else episodes.goal[i]
    return out


class OracleLookAhead(rpa.LookAhead):
    """The look-ahead module (Sec. 3.3) with the simulator's true next states in place of the environment model's:
    the same J rollouts of depth M, look-ahead policy and trajectory encoder, with the rewards of the oracle (one of
    ORACLES). An analysis, not an agent. Set env (the R2RBatch the agent acts in) before a rollout, and for
    other_goal goals (one per episode of env.episodes); each call reads env's viewpoints, views and goals."""

    env, oracle, goals = None, "goal_distance", None

    def forward(self, policy, words, mask, s, h, cell, g=None, feat=None, progress=None):
        """As rpa.LookAhead.forward: s (B, F), h and cell (B, H) -> tau' (B, J traj_hidden)."""
        env = self.env
        if env is None or not np.array_equal(s.cpu().numpy(), env.world.feats[env.vp, env.view]):
            raise RuntimeError("OracleLookAhead.env is not the environment the agent acts in")
        g1 = None if g is None else g[:, None]  # (B, 1, H)
        if self.oracle == "true_states":  # the agent's own rewards: the progress head's, or f_reward's on true states
            step = simulator(env, s.device, env.goal, lambda s_j, a: self.env_model(s_j, a, g1)[1])
        else:
            progress = None  # the simulator's rewards toward the episode's goal, or another episode's
            step = simulator(env, s.device, env.goal if self.oracle == "goal_distance" else self.goals[env.idx])
        states, rewards, _ = self.imagine(policy, words, mask, s, h, cell, step=step, feat=feat, progress=progress)
        return self.encode(states, rewards)


def with_oracle(agent, env, oracle):
    """A copy of the RPA agent whose look-ahead is an OracleLookAhead of the oracle holding the agent's look-ahead
    weights, reading env."""
    out, la = copy.deepcopy(agent), agent.lookahead
    out.lookahead = OracleLookAhead(la.traj_encoder.input_size - 1, agent.cfg, agent.encoder.embedding.num_embeddings)
    out.lookahead.load_state_dict(la.state_dict())
    out.lookahead.env, out.lookahead.oracle = env, oracle
    out.lookahead.goals = other_goals(env.episodes) if oracle == "other_goal" else None
    return out.to(next(agent.parameters()).device).eval()


# ----------------------------------------------------------------------------------------------------------
# Greedy decisions, recorded


def with_envmodel(ckpt, em):
    """The RPA checkpoint ckpt with the environment model of the envmodel checkpoint em in place of its own:
    its weights and the config fields that build it (env_*, p_human). An analysis of that environment model on
    the agent's decisions: the action predictor learned on its own model's imagination, so the agent's SR
    with another model is not a result."""
    model = {k: v for k, v in ckpt["model"].items() if not k.startswith("lookahead.env_model.")}
    model.update({"lookahead.env_model." + k: v for k, v in em["model"].items()})
    fields = {k: v for k, v in em["config"].items() if k.startswith("env_") or k == "p_human"}
    return dict(ckpt, model=model, config=dict(ckpt["config"], **fields))


def greedy(model, env, batch_size, device, what):
    """rpa.evaluate's greedy decoding over env's episodes, on an env that the caller holds (the oracle and the
    recording read its state): the results list."""
    model.eval()
    results, n = [], len(env.episodes)
    with torch.no_grad():
        for start in range(0, n, batch_size):
            obs = env.reset(np.arange(start, min(start + batch_size, n)))
            rpa.rollout(model, env, obs, "greedy", device)
            results += env.trajectories()
            E.progress("\r[imagine] %s: %d/%d episodes" % (what, len(results), n))
    E.progress("\n")
    return results


def probabilities(logits, can_forward):
    """The softmax of the logits (B, A), forward masked where it is not available as rpa.rollout masks it."""
    no_fwd = torch.as_tensor(~can_forward, device=logits.device)[:, None] & (
        torch.arange(A, device=logits.device) == E.FORWARD)  # (B, A)
    return torch.softmax(logits.masked_fill(no_fwd, -1e9), -1).cpu().numpy()  # (B, A)


def compare(s, s_im, r_im, s_tr, r_tr):
    """Imagined against true for the same actions: s (B, F) the decision's state, s_im and s_tr (B, J, M, F),
    r_im and r_tr (B, J, M) -> columns (B, J, M): both rewards, the imagined next state's squared error
    mean_F (s' - s)^2, and that of copying s_t."""
    return {"r_imagined": r_im, "r_true": r_tr, "state_error": ((s_im - s_tr) ** 2).mean(-1),
            "copy_error": ((s[:, None, None] - s_tr) ** 2).mean(-1)}


def imagination(agent, env, batch_size, device):
    """The RPA agent's greedy decisions over env's episodes (rpa.rollout with a recording Agent.act), and at each
    decision of a running episode what its look-ahead imagines beside what the simulator gives for the same
    actions, and the action probabilities with its tau' and with tau' = 0 (Agent.act of the control without
    imagination, the same weights). Returns (records: {column: (N, ...)} in the order (episode, step), results)."""
    world, J, M = env.world, agent.cfg.J, agent.cfg.depth
    zeros = copy.copy(agent)  # the same modules
    zeros.cfg = dataclasses.replace(agent.cfg, imagination="zeros")
    cols = collections.defaultdict(list)

    def act(words, mask, s, a_prev, h, cell, g=None):
        logits, h1, c1, feat = rpa.Agent.act(agent, words, mask, s, a_prev, h, cell, g)  # (B, A): the decision
        blind = rpa.Agent.act(zeros, words, mask, s, a_prev, h, cell, g)[0]  # (B, A) with tau' = 0
        s_im, r_im, a_im = agent.lookahead.imagine(agent.policy, words, mask, s, h1, c1, g, feat=feat,
                                                   progress=agent.progress)  # (B, J, M, F), (B, J, M), (B, J, M)
        a_im = a_im.cpu().numpy()
        s_tr, r_tr = simulated(world, (env.vp * E.N_VIEWS + env.view)[:, None], env.goal[:, None], a_im)
        fwd = world.fwd[env.vp, env.view] >= 0  # (B,)
        row = compare(s.cpu().numpy(), s_im.cpu().numpy(), r_im.cpu().numpy(), s_tr, r_tr)
        row.update(episode=env.idx, step=np.full(len(fwd), env.t), actions=a_im, can_forward=fwd,
                   p_tau=probabilities(logits, fwd), p_zeros=probabilities(blind, fwd))
        for k, v in row.items():
            cols[k].append(v[~env.ended])
        return logits, h1, c1, feat

    watched = copy.copy(agent)  # the same modules, its act recording
    watched.act = act
    results = greedy(watched, env, batch_size, device, "imagination")
    rec = {k: np.concatenate(v) for k, v in cols.items()}
    order = np.lexsort((rec["step"], rec["episode"]))
    return {k: v[order] for k, v in rec.items()}, results


def pearson(x, y):
    """The Pearson correlation of x and y, None where either is constant or there are fewer than two."""
    return float(np.corrcoef(x, y)[0, 1]) if len(x) > 1 and x.std() > 0 and y.std() > 0 else None


def forward_first_step(rec):
    """The first imagined step of the rollout that starts with forward, split by whether forward is available:
    the number of decisions, the mean imagined and true rewards and their correlation."""
    out = {}
    for name, m in (("forward available", rec["can_forward"]), ("forward not available", ~rec["can_forward"])):
        r_im, r_tr = rec["r_imagined"][m, E.FORWARD, 0], rec["r_true"][m, E.FORWARD, 0]  # (n,)
        out[name] = {"n": int(m.sum()), "r_imagined_mean": float(r_im.mean()) if m.any() else None,
                     "r_true_mean": float(r_tr.mean()) if m.any() else None, "reward_pearson": pearson(r_im, r_tr)}
    return out


def per_depth(rec):
    """Over all decisions and rollouts, per depth d = 1..M: the Pearson correlation of r' with r (None where
    either is constant), the mean squared reward error, the mean next-state errors of the model and of
    copying s_t, and the number of imagined steps."""
    out = []
    for d in range(rec["r_true"].shape[2]):
        r_im, r_tr = rec["r_imagined"][:, :, d].ravel(), rec["r_true"][:, :, d].ravel()  # (N J,)
        out.append({"depth": d + 1, "n": len(r_tr), "reward_pearson": pearson(r_im, r_tr),
                    "reward_mse": float(((r_im - r_tr) ** 2).mean()),
                    "state_error": float(rec["state_error"][:, :, d].mean()),
                    "copy_state_error": float(rec["copy_error"][:, :, d].mean())})
    return out


def one_decision(rec, k, episodes):
    """Decision k of the records, as plain lists: per rollout j and depth d its actions, rewards and errors."""
    keys = ("r_imagined", "r_true", "state_error", "copy_error", "p_tau", "p_zeros")
    return {"index": k, "instr_id": episodes.instr_ids[rec["episode"][k]], "step": int(rec["step"][k]),
            "can_forward": bool(rec["can_forward"][k]),
            "actions": [[E.ACTIONS[a] for a in row] for row in rec["actions"][k]],
            **{key: rec[key][k].tolist() for key in keys}}


# ----------------------------------------------------------------------------------------------------------
# The picture


def picture(dec, depths, learned_sr, oracle_sr):
    """Four panels: one decision's imagined and true rewards, its next-state errors, its action probabilities
    with and without tau'; the reward correlation per depth over all decisions; oracle_sr {oracle: SR}. PNG bytes."""
    J, M = len(dec["actions"]), len(dec["actions"][0])
    x = np.array([j * (M + 1) + d for j in range(J) for d in range(M)])  # a group of M bars per rollout
    short = lambda a: "fwd" if a == "forward" else a  # noqa: E731
    ticks = ["%s\nd%d" % (short(dec["actions"][j][d]), d + 1) for j in range(J) for d in range(M)]
    fig, ax = plt.subplots(2, 2, figsize=(13, 8.5))
    ax[0, 0].bar(x - 0.2, np.ravel(dec["r_imagined"]), 0.4, label="imagined r' (environment model)")
    ax[0, 0].bar(x + 0.2, np.ravel(dec["r_true"]), 0.4, label="true r (simulator, same actions)")
    ax[0, 0].set_title("%s, step %d: rewards per rollout j and depth d" % (dec["instr_id"], dec["step"]))
    ax[0, 0].set_ylabel("reward (m toward the goal)")
    ax[0, 1].bar(x - 0.2, np.ravel(dec["state_error"]), 0.4, label="imagined s' against true s")
    ax[0, 1].bar(x + 0.2, np.ravel(dec["copy_error"]), 0.4, label="copying s_t (reference)")
    ax[0, 1].set_title("next-state squared error, mean over features")
    for a in ax[0]:
        a.set_xticks(x, ticks, fontsize=7)
        a.set_xlabel("rollout j (its first action j), then depth d: the action taken at d", fontsize=8)
        a.axhline(0, color="k", lw=0.5)
        a.legend(fontsize=8)
    k = np.arange(A)
    ax[1, 0].bar(k - 0.2, dec["p_tau"], 0.4, label="with the agent's tau'")
    ax[1, 0].bar(k + 0.2, dec["p_zeros"], 0.4, label="with tau' = 0")
    ax[1, 0].set_xticks(k, E.ACTIONS)
    ax[1, 0].set_title("action probabilities at this decision")
    ax[1, 0].legend(fontsize=8)
    r = [np.nan if row["reward_pearson"] is None else row["reward_pearson"] for row in depths]
    ax[1, 1].bar([row["depth"] for row in depths], r)
    ax[1, 1].set_xticks([row["depth"] for row in depths])
    ax[1, 1].set_ylim(-1, 1)
    ax[1, 1].axhline(0, color="k", lw=0.5)
    ax[1, 1].set_xlabel("depth d")
    ax[1, 1].set_title("Pearson r of imagined r' with true r, %d decisions" % (depths[0]["n"] // J))
    fig.suptitle("What the look-ahead imagines. SR: learned look-ahead %.3f; oracles (analyses, not agents): %s"
                 % (learned_sr, ", ".join("%s %.3f" % (k, v) for k, v in oracle_sr.items())), fontsize=10)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()


# ----------------------------------------------------------------------------------------------------------
# Command line


def main(argv=None):
    p = E.ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("ckpt", help="an RPA checkpoint (rpa.py train --phase rpa), not one of --imagination zeros")
    p.add_argument("--split", default="val_unseen", choices=("train", "val_seen", "val_unseen"))
    p.add_argument("--limit", type=E.bounded(int, 0), default=0, help="only the first N instructions (0: all)")
    p.add_argument("--out-dir", required=True, help="write imagination.png and imagination.json here")
    p.add_argument("--decision", type=E.bounded(int, 0), help="the decision to picture, numbered in the order "
                   "(episode, step) from 0 (default: the first where forward is available)")
    p.add_argument("--envmodel", help="analyse this environment model checkpoint (rpa.py train --phase envmodel) "
                   "in the agent's look-ahead instead of its own; the learned row's SR is then not a result")
    p.add_argument("--batch", type=E.bounded(int, 1), default=100)
    p.add_argument("--data-dir", default="")
    p.add_argument("--device", default="auto")
    args = p.parse_args(argv)
    try:
        ckpt = R.load_checkpoint(args.ckpt, rpa.Config, ("rpa",))
        if args.envmodel:
            em = R.load_checkpoint(args.envmodel, rpa.Config, ("envmodel",), ckpt["vocab"], ckpt["feature_dim"])
            ckpt = with_envmodel(ckpt, em)
        cfg = R.config_from(ckpt, rpa.Config, args.ckpt)
        if cfg.imagination == "zeros":
            raise E.DataError("%s was trained with --imagination zeros: its look-ahead never runs, so nothing "
                              "imagined can be compared" % args.ckpt)
        cfg.data_dir, cfg.device = args.data_dir, args.device
        R.validate(cfg)
        outs = [os.path.join(args.out_dir, "imagination." + ext) for ext in ("png", "json")]
        data_dir = E.resolve_data_dir(args.data_dir or None)
        for out in outs:
            E.check_output(out, [p for p in (args.ckpt, args.envmodel) if p] + E.inputs_of(data_dir, [cfg.features]))
        world, eps, _ = R.load_splits(cfg, [args.split], ckpt["vocab"], log=E.progress)
        if world.feature_dim != ckpt["feature_dim"]:
            raise E.DataError("%s has feature dimension %d; %s gives %d"
                              % (args.ckpt, ckpt["feature_dim"], cfg.features, world.feature_dim))
        device = R.pick_device(cfg)
        agent = rpa.agent_from_checkpoint(ckpt, args.ckpt).to(device).eval()
        episodes = eps[args.split].first(args.limit)
        env = E.R2RBatch(world, episodes, args.batch, max_steps=cfg.max_steps)
        rec, results = imagination(agent, env, args.batch, device)
        oracles = {name: E.score(world, episodes, greedy(with_oracle(agent, env, name), env, args.batch, device,
                                                         "oracle " + name))[0] for name in ORACLES}
        k = int(np.argmax(rec["can_forward"])) if args.decision is None else args.decision
        if k >= len(rec["step"]):
            raise E.DataError("--decision %d: there are %d decisions (0 to %d)" % (k, len(rec["step"]),
                                                                                len(rec["step"]) - 1))
        depths, learned_m = per_depth(rec), E.score(world, episodes, results)[0]
        res = {"checkpoint": args.ckpt, "envmodel": args.envmodel, "split": args.split, "episodes": len(episodes),
               "decisions": len(rec["step"]), "J": cfg.J, "M": cfg.depth, "per_depth": depths,
               "forward_first_step": forward_first_step(rec), "learned": learned_m,
               "oracles": {name: dict(m, label=ORACLES[name]) for name, m in oracles.items()},
               "decision": one_decision(rec, k, episodes)}
        png = picture(res["decision"], depths, learned_m["SR"], {name: m["SR"] for name, m in oracles.items()})
        E.atomic_save(outs[0], lambda f: f.write(png))
        E.write_json(outs[1], res)
        print("| depth | Pearson r(r', r) | reward MSE | state error | copy-s_t error |\n|---:|---:|---:|---:|---:|")
        for row in depths:
            r = "n/a" if row["reward_pearson"] is None else "%.3f" % row["reward_pearson"]
            print("| %d | %s | %.4f | %.4f | %.4f |" % (row["depth"], r, row["reward_mse"], row["state_error"],
                                                         row["copy_state_error"]))
        print("\n| %s | SR | SPL | NE |\n|---|---:|---:|---:|" % args.split)
        learned = "learned look-ahead" + (" with --envmodel (not a result)" if args.envmodel else "")
        for name, m in ((learned, learned_m), *(("oracle %s: %s" % (k, ORACLES[k]), m) for k, m in oracles.items())):
            print("| %s | %.3f | %.3f | %.2f |" % (name, m["SR"], m["SPL"], m["NE"]))
        print("\nwrote %s and %s" % tuple(outs))
        sys.stdout.flush()  # here, not at exit: a reader that has gone (| head) is answered by cli_exit
    except (E.DataError, KeyboardInterrupt, BrokenPipeError) as err:
        return E.cli_exit(err)
    return 0


if __name__ == "__main__":
    sys.exit(main())

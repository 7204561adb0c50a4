"""Greedy RPA inference in pure NumPy from `python rpa.py export CKPT OUT.npz`: it needs only env_r2r.py beside it.

rpa.py's agent (Wang et al., ECCV 2018), a pure function per module over the export nested by state_dict key, in
torch's layout (x @ W.T + b, LSTM gates i, f, g, o): docs/numpy.md. Shape legend (as rpa.py): B batch, L words, H
hidden, F state features, J look-ahead rollouts, M depth, A actions, T steps, K rows per episode (1 or J)."""
import json, os, sys, time

try:  # a Ctrl-C while NumPy imports is main()'s one line and exit 130 (the other commands: support/__init__.py)
    import numpy as np, env_r2r as E
except KeyboardInterrupt as interrupted:
    sys.exit(__import__("env_r2r").cli_exit(interrupted))

A = E.N_ACTIONS
START = A  # the <start> token of the previous-action embedding
EXPORT_FORMAT = 3  # 3: the layers named in the keys (policy.head.fc1), as the plain modules of rpa.py
SIZES = {"J": A - 1, "depth": 20, "max_steps": 1000, **dict.fromkeys(("word_emb", "enc_hidden", "hidden", "action_emb",
         "env_action_emb", "env_proj", "traj_hidden"), 1 << 14)}  # the config's integers read here, 1 to their bound


# ----------------------------------------------------------------------------------------------------------
# The model: its layers, then one function per module of rpa.py
def linear(x, weight, bias):
    """nn.Linear: [..., in] -> [..., out], as one 2-D matmul (NumPy runs 3-D @ 2-D as one per leading index)."""
    return (x.reshape(-1, x.shape[-1]) @ weight.T + bias).reshape(*x.shape[:-1], len(weight))

def mlp(p, x, act):
    """rpa.mlp: the layers fc1, fc2, ... with act between them. [..., in] -> [..., out]."""
    for k in range(1, len(p)):
        x = act(linear(x, **p["fc%d" % k]))
    return linear(x, **p["fc%d" % len(p)])

def relu(x):
    return np.maximum(x, 0)

def sigmoid(x):
    return 0.5 * np.tanh(0.5 * x) + 0.5  # = 1 / (1 + exp(-x)) to float32 rounding, without overflow

def lstm_cell(xw, h, cell, weight_hh, bias_hh):
    """nn.LSTMCell from xw = W_ih x + b_ih: [..., 4H], h and cell [..., H] -> h, cell [..., H]."""
    i, f, g, o = np.split(xw + linear(h, weight_hh, bias_hh), 4, -1)
    cell = sigmoid(f) * cell + sigmoid(i) * np.tanh(g)
    return sigmoid(o) * np.tanh(cell), cell

def language_encoder(p, instr, lengths):
    """LanguageEncoder, Sec. 3.2, App. B: w_i = tanh(W_proj LSTM(embed(x))_i). instr (B, L), lengths (B,) -> w, mask."""
    lstm, out = p["lstm"], []
    # W_ih embed(x) + b_ih is a row of W_ih E + b_ih: one matmul over the vocabulary, then a lookup per word
    table = linear(p["embedding"]["weight"], lstm["weight_ih_l0"], lstm["bias_ih_l0"])  # (V, 4 enc_hidden)
    h = cell = np.zeros((len(instr), lstm["weight_hh_l0"].shape[1]), np.float32)  # (B, enc_hidden)
    for t in range(instr.shape[1]):  # the padding too, as nn.LSTM: it follows the words
        h, cell = lstm_cell(table[instr[:, t]], h, cell, lstm["weight_hh_l0"], lstm["bias_hh_l0"])  # (B, enc_hidden)
        out.append(h)
    return np.tanh(linear(np.stack(out, 1), **p["proj"])), np.arange(instr.shape[1]) < lengths[:, None]  # w, mask

def attend(h, words, mask):
    """Sec. 3.4, Eqs. 4-5: c_t = sum_i softmax_i(h_{t-1}^T w_i) w_i. h (B, K, H) over words (B, L, H) -> c (B, K, H)."""
    e = np.where(mask[:, None], h @ words.transpose(0, 2, 1), np.float32(-np.inf))  # (B, K, L) Eq. 5
    alpha = np.exp(e - e.max(-1, keepdims=True))  # (B, K, L)
    return (alpha / alpha.sum(-1, keepdims=True)) @ words  # (B, K, H) Eq. 4

def policy_step(p, words, mask, s, a_prev, h, cell):
    """RecurrentPolicy.step, Sec. 3.4, Eq. 6: h_t = LSTM(h_{t-1}, [c_t, s_t, a_{t-1}]), for K rows per episode."""
    c, lstm = attend(h, words, mask), p["lstm"]  # (B, K, H) Eqs. 4-5 on h_{t-1} (B, K, H)
    x = np.concatenate([c, s, p["action_embedding"]["weight"][a_prev]], -1)  # (B, K, H + F + action_emb); s (B, K, F)
    h, cell = lstm_cell(linear(x, lstm["weight_ih"], lstm["bias_ih"]), h, cell, lstm["weight_hh"], lstm["bias_hh"])
    return np.concatenate([h, c], -1), h, cell  # (B, K, 2H) [h_t; c_t], the head's input; h, cell (B, K, H)

def environment_model(p, cfg, s, a):
    """EnvironmentModel, Sec. 3.4, Appendix B: s (B, K, F), a (B, K) -> s'_{t+1} (B, K, F), r'_t (B, K)."""
    z = relu(linear(np.concatenate([s, p["action_embedding"]["weight"][a]], -1), **p["proj"]))  # (B, K, env_proj)
    out = mlp(p["transition"], z, relu)  # (B, K, F) f_transition(f_proj(s_t, a_t)), Eq. 2 (+ s_t with env_residual)
    return s + out if cfg["env_residual"] else sigmoid(out), mlp(p["reward"], z, relu)[..., 0]  # Eq. 3: f_reward

def look_ahead(p, cfg, policy, words, mask, s, h, cell, feat, progress=None):
    """LookAhead.forward, Sec. 3.3, Fig. 2(b), Alg. 1 lines 12-13: J rollouts of depth M; h, cell, feat after s_t."""
    B, J, M, enc = len(s), cfg["J"], cfg["depth"], p["traj_encoder"]
    a, steps = np.broadcast_to(np.arange(J), (B, J)), []  # (B, J) a'_t = the j-th action
    s_j, h, cell, feat = (np.broadcast_to(x[:, None], (B, J, x.shape[1])) for x in (s, h, cell, feat))  # (B, J, *)
    for d in range(M):
        if progress is not None:  # beyond the paper: rpa.progress_rewards, r'_{t+d} (B, J) of a'_{t+d} at feat, s_j
            r_p = np.take_along_axis(mlp(progress, np.concatenate([feat, s_j], -1), relu), a[..., None], -1)[..., 0]
        s_j, r_j = environment_model(p["env_model"], cfg, s_j, a)  # (B, J, F), (B, J): s'_{t+d+1}, r'_{t+d}
        steps.append(np.concatenate([s_j, (r_j if progress is None else r_p)[..., None]], -1))  # (B, J, F + 1)
        if d + 1 < M:
            feat, h, cell = policy_step(policy, words, mask, s_j, a, h, cell)  # (B, J, 2H)
            a = mlp(policy["head"], feat, np.tanh).argmax(-1)  # (B, J) a'_{t+d+1}, the look-ahead policy's greedy one
    tau = c = np.zeros((B, J, enc["weight_hh"].shape[1]), np.float32)  # (B, J, traj_hidden)
    for x in steps:  # the trajectory encoder reads the imagined steps in time order
        tau, c = lstm_cell(linear(x, enc["weight_ih"], enc["bias_ih"]), tau, c, enc["weight_hh"], enc["bias_hh"])
    return tau.reshape(B, -1)  # (B, J traj_hidden): [tau'_1 .. tau'_J], concatenated

def act(params, cfg, words, mask, s, a_prev, h, cell):
    """Agent.act, Fig. 2(a): the model-free agent, or RPA. s (B, F), a_prev (B,), h, cell (B, H) -> logits, h, cell."""
    policy = params["policy"]
    feat, h, cell = (y[:, 0] for y in policy_step(policy, words, mask, *(x[:, None] for x in (s, a_prev, h, cell))))
    head = mlp(policy["head"], feat, np.tanh)  # (B, A) the model-free logits
    if "predictor" not in params:
        return head, h, cell
    zeros = cfg["imagination"] == "zeros"  # the control without imagination: tau' = 0, all else as RPA
    tau = (np.zeros((len(s), cfg["J"] * cfg["traj_hidden"]), np.float32) if zeros  # (B, J traj_hidden)
           else look_ahead(params["lookahead"], cfg, policy, words, mask, s, h, cell, feat, params.get("progress")))
    logits = mlp(params["predictor"], np.concatenate([tau, feat], -1), relu)  # (B, A) over [tau'_1 .. tau'_J, h_t, c_t]
    return logits + head if cfg["predictor_residual"] else logits, h, cell

def rollout(params, cfg, env, obs):
    """rpa.rollout, greedy -> logits (T, B, A), actions (T, B), computing only the episodes still running."""
    words, mask = language_encoder(params["encoder"], obs["instr"], obs["instr_len"])  # (B, L, H), (B, L)
    B, text, out = len(words), (words, mask), []
    h, cell, a_prev = *np.zeros((2, B, words.shape[-1]), np.float32), np.full(B, START)  # (B, H), (B, H), (B,)
    while len(out) < cfg["max_steps"] and not obs["ended"].all():  # at most max_steps actions
        live = np.flatnonzero(~obs["ended"])  # (n,) without dropout a row does not depend on the others
        if len(live) < len(text[0]):  # episodes ended: their words leave the batch
            text = words[live], mask[live]
        logits = np.zeros((B, A), np.float32)  # (B, A): 0 for an ended episode, its action stop
        logits[live], h[live], cell[live] = act(params, cfg, *text, obs["feature"][live], a_prev[live], h[live],
                                                cell[live])
        logits[~obs["can_forward"], E.FORWARD] = -1e9  # forward is masked where it is not available
        a_prev = np.where(obs["ended"], E.STOP, logits.argmax(-1))  # (B,)
        out.append((logits, a_prev))
        obs = env.step(a_prev)
    return tuple(map(np.stack, zip(*out)))  # (T, B, A), (T, B)

def evaluate(params, cfg, world, episodes, batch_size, limit=0):
    """rpa.evaluate: greedy decoding of the episodes (the first `limit` when > 0) -> (metrics, results)."""
    episodes, results = episodes.first(limit), []
    env = E.R2RBatch(world, episodes, batch_size, max_steps=cfg["max_steps"])
    for s in range(0, len(episodes), batch_size):
        rollout(params, cfg, env, env.reset(np.arange(s, min(s + batch_size, len(episodes)))))
        results += env.trajectories()
    return E.score(world, episodes, results)[0], results


# ----------------------------------------------------------------------------------------------------------
# The export, checked whole first (state_dict keys, and __meta__: format, phase, config, vocab...), and the CLI
def shapes(phase, c, V, F):
    """{state_dict key: shape} of the agent that rpa.py builds for this phase, config c, V words and F features."""
    H, T, P, Q, e = c["hidden"], c["traj_hidden"], c["env_proj"], c["env_action_emb"], "lookahead.env_model."
    want = {"encoder.embedding.weight": (V, c["word_emb"]), "policy.action_embedding.weight": (A + 1, c["action_emb"])}
    lstms = [("encoder.lstm", c["word_emb"], c["enc_hidden"], "_l0"), ("policy.lstm", H + F + c["action_emb"], H, "")]
    linears = [("encoder.proj", c["enc_hidden"], H), ("policy.head.fc1", 2 * H, H), ("policy.head.fc2", H, A)]
    if phase == "rpa":  # Appendix B's sizes, as rpa.py
        want[e + "action_embedding.weight"] = (A, Q)
        lstms.append(("lookahead.traj_encoder", F + 1, T, ""))
        linears += [(e + "proj", F + Q, P), (e + "transition.fc1", P, 256), (e + "transition.fc2", 256, 512),
                    (e + "transition.fc3", 512, F), (e + "reward.fc1", P, 256), (e + "reward.fc2", 256, 1),
                    ("predictor.fc1", c["J"] * T + 2 * H, 512), ("predictor.fc2", 512, 256), ("predictor.fc3", 256, A)]
    if c["progress"]:  # beyond the paper (Config.progress), in any phase, as Agent builds it
        linears += [("progress.fc1", 2 * H + F, 256), ("progress.fc2", 256, A)]
    for k, n_in, n, x in lstms:  # (key, input, hidden, suffix): nn.LSTM's layer 0, or an nn.LSTMCell
        want.update({k + ".weight_ih" + x: (4 * n, n_in), k + ".weight_hh" + x: (4 * n, n),
                     k + ".bias_ih" + x: (4 * n,), k + ".bias_hh" + x: (4 * n,)})
    for k, n_in, n_out in linears:
        want.update({k + ".weight": (n_out, n_in), k + ".bias": (n_out,)})
    return want

def load_export(path):
    """(params, meta) of an export: float32 arrays nested by state_dict key, checked for rpa.py's shapes, finite."""
    flat, meta = E.read_npz(path, "an export of rpa.py", "__meta__")
    fmt = meta.get("format") if isinstance(meta, dict) else None
    E.need(fmt == EXPORT_FORMAT, "%s: export format %r; this infer_numpy.py reads format %d (re-export it with the "
           "matching rpa.py)" % (path, fmt, EXPORT_FORMAT))
    c = {"progress": False, **meta["config"]} if isinstance(meta.get("config"), dict) else {}  # no progress: older
    config_ok = (all(type(c.get(k)) is int and 0 < c[k] <= hi for k, hi in SIZES.items())
                 and all(type(c.get(k)) is bool for k in ("env_residual", "predictor_residual", "progress"))
                 and c.get("imagination") in ("learned", "untrained", "zeros") and isinstance(c.get("features"), str))
    ok = {"phase": meta.get("phase") in ("xe", "rl", "rpa"), "vocab": E.is_list_of(meta.get("vocab"), str),
          "feature_dim": type(meta.get("feature_dim")) is int, "config": config_ok}
    E.need(all(ok.values()), "%s: __meta__ lacks or has a bad %s" % (path, ", ".join(k for k in ok if not ok[k])))
    return E.checked_arrays(path, flat, shapes(meta["phase"], c, len(meta["vocab"]), meta["feature_dim"]),
                            "a %s model" % meta["phase"], "its config, vocabulary and feature_dim"), meta

def main(argv=None):
    p = E.ArgParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model", help="an .npz written by `python rpa.py export CKPT OUT.npz`")
    p.add_argument("--split", default="val_unseen", help="val_seen, val_unseen or train (scored splits)")
    p.add_argument("--out", help="write the results JSON (official format) here")
    p.add_argument("--batch", type=E.bounded(int, 1), default=100)
    p.add_argument("--limit", type=E.bounded(int, 0), default=0, help="only the first N instructions (0: all)")
    p.add_argument("--data-dir", default="", help="R2R data (default: $R2R_DATA, else ./data/r2r)")
    args = p.parse_args(argv)
    try:
        params, meta = load_export(args.model)
        cfg, F, data_dir = meta["config"], meta["feature_dim"], E.resolve_data_dir(args.data_dir or None)
        E.check_output(args.out, [args.model, *E.inputs_of(data_dir, [cfg["features"]])])
        world, episodes, _ = E.load(data_dir, args.split, cfg["features"], meta["vocab"], E.progress)
        E.need(world.feature_dim == F, "%s: feature dimension %d; the data has %d" % (args.model, F, world.feature_dim))
        t0 = time.time()
        metrics, results = evaluate(params, cfg, world, episodes, args.batch, args.limit)
        dt, name = time.time() - t0, "%s %s" % (os.path.basename(args.model), args.split)
        print("%s: %d episodes in %.1f s (%.0f episodes/s)" % (name, len(results), dt, len(results) / dt))
        E.write_json(args.out, results) if args.out else None
        # the human table, then the metrics JSON, flushed here, not at exit: a reader gone (| head) meets cli_exit
        print(E.metrics_table({name: metrics}), json.dumps(metrics), sep="\n", flush=True)
    except (E.DataError, KeyboardInterrupt, BrokenPipeError) as err:
        return E.cli_exit(err)
    return 0


if __name__ == "__main__":
    sys.exit(main())

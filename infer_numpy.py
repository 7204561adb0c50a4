"""Greedy RPA inference in pure NumPy, from the weights that `python rpa.py export CKPT OUT.npz` writes.

The agent of rpa.py (Wang, Xiong, Wang and Wang, ECCV 2018), no torch anywhere in the import chain: one pure
function per module of rpa.py, named as it, over the exported arrays nested by state_dict key
(`p["policy"]["lstm"]["weight_ih"]` is `policy.lstm.weight_ih`) in torch's layout (`x @ W.T + b`, LSTM gates
i, f, g, o). Read it beside rpa.py's model section. The layer sizes are those of the arrays.

    python infer_numpy.py MODEL.npz --split val_unseen [--out results.json] [--batch 100]

Shape legend (as rpa.py): B batch, L words, H hidden, F state features, J look-ahead rollouts, M look-ahead
depth, A actions (6), T steps, K rows per episode (1 on the model-free path, J in imagination).
"""
import argparse
import functools
import json
import os
import sys
import time

import numpy as np

import env_r2r as E

EXPORT_FORMAT = 2  # rpa.EXPORT_FORMAT, repeated: importing rpa would import torch
A = E.N_ACTIONS
START = A  # the <start> token of the previous-action embedding


# ----------------------------------------------------------------------------------------------------------
# Layers


def linear(x, weight, bias):
    """nn.Linear: [..., in] -> [..., out], as one 2-D matmul (NumPy runs 3-D @ 2-D as one per leading index)."""
    return (x.reshape(-1, x.shape[-1]) @ weight.T + bias).reshape(*x.shape[:-1], len(weight))


def relu(x):
    return np.maximum(x, 0)


def sigmoid(x):
    return 0.5 * np.tanh(0.5 * x) + 0.5  # = 1 / (1 + exp(-x)) to float32 rounding, without overflow, faster


def softmax(x, axis=-1):
    e = np.exp(x - x.max(axis, keepdims=True))
    return e / e.sum(axis, keepdims=True)


def lstm_cell(xw, h, m, weight_hh, bias_hh):
    """One step of nn.LSTMCell (or nn.LSTM), gates i, f, g, o, from xw = W_ih x + b_ih, the input's share that
    each caller computes its own way. [..., 4H], [..., H], [..., H], broadcasting -> h, m [..., H]."""
    i, f, g, o = np.split(xw + linear(h, weight_hh, bias_hh), 4, -1)
    m = sigmoid(f) * m + sigmoid(i) * np.tanh(g)
    return sigmoid(o) * np.tanh(m), m


# ----------------------------------------------------------------------------------------------------------
# The model: one function per module of rpa.py


def language_encoder(p, instr, lengths):
    """LanguageEncoder, Sec. 3.2: instr (B, L), lengths (B,) -> text: the word features w (B, L, H), mask (B, L).
    The LSTM steps only the rows still reading: padding follows the words and is masked out of attention, so the
    steps over it that rpa.py takes change nothing (here w is tanh(b_proj) there). No w^T: only torch's bmm wants it."""
    lstm, (B, L) = p["lstm"], instr.shape
    # W_ih embed(x) + b_ih is a row of W_ih E + b_ih: one matmul over the V words of the vocabulary, then lookups
    table = linear(p["embedding"]["weight"], lstm["weight_ih_l0"], lstm["bias_ih_l0"])  # (V, 4 enc_hidden)
    h, m = np.zeros((2, B, lstm["weight_hh_l0"].shape[1]), np.float32)  # (B, enc_hidden) each
    out = np.zeros((B, L, h.shape[1]), np.float32)  # (B, L, enc_hidden)
    mask = np.arange(L)[None] < lengths[:, None]  # (B, L)
    for t in range(L):
        k = mask[:, t]  # (B,) the rows still reading
        h[k], m[k] = lstm_cell(table[instr[k, t]], h[k], m[k], lstm["weight_hh_l0"], lstm["bias_hh_l0"])
        out[k, t] = h[k]
    return np.tanh(linear(out, **p["proj"])), mask  # (B, L, H), (B, L)


def attend(h, text):
    """Sec. 3.2: e_{t,i} = h_{t-1}^T w_i, alpha = softmax(e), c_t = sum_i alpha_i w_i. h (B, K, H) -> c (B, K, H)."""
    words, mask = text
    e = np.where(mask[..., None], words @ h.transpose(0, 2, 1), np.float32(-np.inf))  # (B, L, K), faster than h w^T
    return softmax(e, 1).transpose(0, 2, 1) @ words  # (B, K, H)


def policy_step(p, text, s, a_prev, h, m):
    """RecurrentPolicy.step: s (B, K, F), a_prev (B, K), h and m (B, K or 1, H) -> [h_t; c_t] (B, K, 2H), h, m.
    W_ih [c; s; embed(a)] = W_c c + W_s s + (W_a E)[a]: the action's share is a lookup in a table of A + 1
    rows, and where the J rollouts share h (imagination's first step), c and the shares of c and h are computed
    once per episode."""
    lstm, H, F = p["lstm"], h.shape[-1], s.shape[-1]
    W = lstm["weight_ih"]  # (4H, H + F + action_emb)
    c = attend(h, text)  # (B, K or 1, H)
    xw = linear(s, W[:, H: H + F], lstm["bias_ih"]) + linear(c, W[:, :H], 0)  # (B, K, 4H)
    xw += (p["action_embedding"]["weight"] @ W[:, H + F:].T)[a_prev]  # (B, K, 4H)
    h, m = lstm_cell(xw, h, m, lstm["weight_hh"], lstm["bias_hh"])  # (B, K, H)
    return np.concatenate([h, np.broadcast_to(c, h.shape)], -1), h, m  # (B, K, 2H)


def policy_head(p, feat):
    """RecurrentPolicy.head, Linear-Tanh-Linear: [..., 2H] -> [..., A]."""
    return linear(np.tanh(linear(feat, **p["head"]["0"])), **p["head"]["2"])


def environment_model(p, cfg, s, a):
    """EnvironmentModel, Sec. 3.3: s (B, K or 1, F), a (B, K) -> s'_{t+1} (B, K, F), r'_t (B, K).
    f_proj [s; embed(a)] = W_s s + (W_a E)[a]: the action's share is a lookup in a table of A rows, and the
    state's share is computed once for the J actions tried from one state."""
    W, F, tr, rw = p["proj"]["0"]["weight"], s.shape[-1], p["transition"], p["reward"]
    by_action = p["action_embedding"]["weight"] @ W[:, F:].T  # (A, env_proj)
    z = relu(linear(s, W[:, :F], p["proj"]["0"]["bias"]) + by_action[a])  # (B, K, env_proj)
    out = linear(relu(linear(relu(linear(z, **tr["0"])), **tr["2"])), **tr["4"])  # (B, K, F)
    s_next = s + out if cfg["env_residual"] else sigmoid(out)  # (B, K, F)
    return s_next, linear(relu(linear(z, **rw["0"])), **rw["2"])[..., 0]  # (B, K, F), (B, K)


def look_ahead(p, cfg, policy, text, s, h, m):
    """LookAhead.forward, Sec. 3.3, Algorithm 1 lines 10-16: J imagined rollouts of depth M from s_t, the j-th
    starting with action j, the look-ahead policy (the model-free one, greedy, no forward mask) choosing the
    rest. s (B, F), h and m (B, H) the policy's state after reading s_t -> tau' (B, J traj_hidden)."""
    B, J, M, enc = s.shape[0], cfg["J"], cfg["depth"], p["traj_encoder"]
    a = np.broadcast_to(np.arange(J), (B, J))  # (B, J) a'_t = the j-th action
    s_j, h, m = s[:, None], h[:, None], m[:, None]  # (B, 1, F), (B, 1, H): the J rollouts start alike
    states, rewards = [], []
    for d in range(M):
        s_j, r_j = environment_model(p["env_model"], cfg, s_j, a)  # (B, J, F), (B, J): s'_{t+d+1}, r'_{t+d}
        states.append(s_j)
        rewards.append(r_j)
        if d + 1 < M:
            feat, h, m = policy_step(policy, text, s_j, a, h, m)  # (B, J, 2H)
            a = policy_head(policy, feat).argmax(-1)  # (B, J) a'_{t+d+1}
    x = np.concatenate([np.stack(states, 2), np.stack(rewards, 2)[..., None]], -1)  # (B, J, M, F + 1)
    tau = m = np.zeros((B * J, enc["weight_hh"].shape[1]), np.float32)  # (B J, traj_hidden)
    for d in range(M):  # the trajectory encoder reads the imagined steps in time order
        xw = linear(x[:, :, d].reshape(B * J, -1), enc["weight_ih"], enc["bias_ih"])  # (B J, 4 traj_hidden)
        tau, m = lstm_cell(xw, tau, m, enc["weight_hh"], enc["bias_hh"])  # (B J, traj_hidden)
    return tau.reshape(B, -1)  # (B, J traj_hidden): [tau'_1 .. tau'_J], concatenated


def predictor(p, x):
    """The action predictor over [tau'_1 .. tau'_J, h_t, c_t]: (B, J traj_hidden + 2H) -> (B, A)."""
    return linear(relu(linear(relu(linear(x, **p["0"])), **p["2"])), **p["4"])


def act(params, cfg, text, s, a_prev, h, m):
    """Agent.act, one decision: s (B, F), a_prev (B,), h and m (B, H) -> logits (B, A), h, m."""
    policy = params["policy"]
    feat, h, m = policy_step(policy, text, s[:, None], a_prev[:, None], h[:, None], m[:, None])  # (B, 1, 2H)
    feat, h, m = feat[:, 0], h[:, 0], m[:, 0]  # (B, 2H), (B, H), (B, H)
    if "lookahead" not in params:
        return policy_head(policy, feat), h, m  # the model-free agent
    tau = look_ahead(params["lookahead"], cfg, policy, text, s, h, m)  # (B, J traj_hidden)
    logits = predictor(params["predictor"], np.concatenate([tau, feat], -1))  # (B, A)
    if cfg["predictor_residual"]:
        logits = logits + policy_head(policy, feat)
    return logits, h, m


def rollout(params, cfg, env, obs):
    """rpa.rollout, greedy: one batch of episodes, at most max_steps actions, the forward logit masked where
    forward is not available. -> logits (T, B, A), actions (T, B).

    Only the episodes still running are computed: without dropout a row's values do not depend on the other
    rows (rpa.rollout computes every row: in training, dropout's random draws depend on the batch's shape).
    An ended episode's logits are 0 (before the forward mask) and its action is stop."""
    words, mask = language_encoder(params["encoder"], obs["instr"], obs["instr_len"])  # (B, L, H), (B, L)
    B = len(obs["ended"])
    h, m = np.zeros((2, B, words.shape[-1]), np.float32)  # (B, H) each
    a_prev = np.full(B, START)  # (B,)
    all_logits, actions, text = [], [], (words, mask)
    for t in range(cfg["max_steps"]):
        live = np.flatnonzero(~obs["ended"])  # (n,) the episodes still running
        if len(live) == 0:
            break
        if len(live) < len(text[0]):  # episodes ended: their word features leave the batch
            text = (words[live], mask[live])
        logits = np.zeros((B, A), np.float32)  # (B, A)
        logits[live], h[live], m[live] = act(params, cfg, text, obs["feature"][live], a_prev[live], h[live], m[live])
        no_fwd = ~obs["can_forward"][:, None] & (np.arange(A) == E.FORWARD)  # (B, A)
        logits = np.where(no_fwd, np.float32(-1e9), logits)  # (B, A) forward is masked where it is not available
        a = np.where(obs["ended"], E.STOP, logits.argmax(-1))  # (B,)
        all_logits.append(logits)
        actions.append(a)
        obs = env.step(a)
        a_prev = a
    return np.stack(all_logits), np.stack(actions)  # (T, B, A), (T, B)


def evaluate(params, cfg, world, episodes, batch_size, limit=0):
    """rpa.evaluate: greedy decoding of the episodes (the first `limit` when > 0) -> (metrics, results)."""
    episodes = episodes.first(limit)
    env = E.R2RBatch(world, episodes, batch_size, max_steps=cfg["max_steps"])
    results = []
    for s in range(0, len(episodes), batch_size):
        rollout(params, cfg, env, env.reset(np.arange(s, min(s + batch_size, len(episodes)))))
        results += env.trajectories()
    return E.score(world, episodes, results)[0], results


# ----------------------------------------------------------------------------------------------------------
# Loading an export: all that the functions above rely on is checked here, before anything runs


def layout(meta, w):
    """{key: shape} of the arrays that the functions above read for meta's phase, w being the export's arrays. A
    layer's input width is that of what feeds it (the vocabulary, the features, J, A, the layer before); its
    output width is read off its own rows, so that the layer sizes are defined once, in rpa.py."""
    F, V, J, want = meta["feature_dim"], len(meta["vocab"]), meta["config"]["J"], {}

    def size(key, axis):  # -1 where the array is absent or not 2-D: load then names it
        return w[key].shape[axis] if key in w and w[key].ndim == 2 else -1

    def lin(key, n_in, n_out=None):  # nn.Linear -> its output width
        n_out = size(key + ".weight", 0) if n_out is None else n_out
        want.update({key + ".weight": (n_out, n_in), key + ".bias": (n_out,)})
        return n_out

    def lstm(key, n_in, n=None, sfx=""):  # nn.LSTMCell, or nn.LSTM's layer 0 (sfx _l0) -> its hidden width
        n = size(key + ".weight_hh" + sfx, 0) // 4 if n is None else n
        want.update({key + ".weight_ih" + sfx: (4 * n, n_in), key + ".weight_hh" + sfx: (4 * n, n),
                     key + ".bias_ih" + sfx: (4 * n,), key + ".bias_hh" + sfx: (4 * n,)})
        return n

    def emb(key, rows):  # nn.Embedding -> its width
        want[key + ".weight"] = (rows, size(key + ".weight", 1))
        return want[key + ".weight"][1]

    H = lin("encoder.proj", lstm("encoder.lstm", emb("encoder.embedding", V), sfx="_l0"))  # the word features w
    lstm("policy.lstm", H + F + emb("policy.action_embedding", A + 1), n=H)  # its h attends over w: width H
    lin("policy.head.2", lin("policy.head.0", 2 * H), A)
    if meta["phase"] == "rpa":
        env = "lookahead.env_model."
        z = lin(env + "proj.0", F + emb(env + "action_embedding", A))
        lin(env + "transition.4", lin(env + "transition.2", lin(env + "transition.0", z)), F)
        lin(env + "reward.2", lin(env + "reward.0", z), 1)
        tau = lstm("lookahead.traj_encoder", F + 1)
        lin("predictor.4", lin("predictor.2", lin("predictor.0", J * tau + 2 * H)), A)
    return want


def need(ok, path, why):
    if not ok:  # a file that is not an export this file can run: one line
        raise E.DataError("%s: %s" % (path, why))


def load(path):
    """(params, meta) of an export, its float32 arrays nested by state_dict key, after every check they need."""
    flat = E.read_npz(path, "an export of rpa.py")
    need("__meta__" in flat, path, "no __meta__: not an export of rpa.py")
    try:
        meta = json.loads(str(flat.pop("__meta__")[()]))
    except ValueError as err:
        raise E.DataError("%s: __meta__ is not a JSON string (%s)" % (path, err)) from None
    fmt = meta.get("format") if isinstance(meta, dict) else None
    need(fmt == EXPORT_FORMAT, path, "export format %r; this infer_numpy.py reads format %d (re-export it with the "
         "matching rpa.py)" % (fmt, EXPORT_FORMAT))
    c, count = meta["config"] if isinstance(meta.get("config"), dict) else {}, lambda x: type(x) is int and x >= 1
    bad = [k for k, ok in {
        "phase": meta.get("phase") in ("xe", "rl", "rpa"), "vocab": E.is_list_of(meta.get("vocab"), str),
        "feature_dim": count(meta.get("feature_dim")), "config.J": count(c.get("J")) and c["J"] < A,
        "config.depth": count(c.get("depth")), "config.max_steps": count(c.get("max_steps")),
        "config.features": type(c.get("features")) is str, "config.env_residual": type(c.get("env_residual")) is bool,
        "config.predictor_residual": type(c.get("predictor_residual")) is bool}.items() if not ok]
    need(not bad, path, "__meta__ lacks or has a bad %s" % ", ".join(bad))
    want = layout(meta, flat)
    missing, unexpected = sorted(set(want) - set(flat)), sorted(set(flat) - set(want))
    need(not missing + unexpected, path, "%d missing and %d unexpected key(s) for a %s model, e.g. %s"
         % (len(missing), len(unexpected), meta["phase"], (missing + unexpected + [""])[0]))
    for k, shape in want.items():
        need(flat[k].shape == shape and flat[k].dtype.kind == "f", path, "%s is %s %s; the arrays it joins, the "
             "vocabulary, feature_dim and J need float %s" % (k, flat[k].dtype, flat[k].shape, shape))
    params = {}
    for key, v in flat.items():  # "policy.lstm.weight_ih" -> params["policy"]["lstm"]["weight_ih"]
        *parents, leaf = key.split(".")
        # a matrix is kept column-major, its values and shape torch's: W.T is then contiguous, the operand that
        # OpenBLAS multiplies fastest in x @ W.T (about 4 % of a rollout)
        v = np.asfortranarray(v, np.float32) if v.ndim == 2 else v.astype(np.float32)
        functools.reduce(lambda node, k: node.setdefault(k, {}), parents, params)[leaf] = v
    return params, meta


# ----------------------------------------------------------------------------------------------------------
# CLI


def main(argv=None):
    p = E.ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", help="an .npz written by `python rpa.py export CKPT OUT.npz`")
    p.add_argument("--split", default="val_unseen", help="val_seen, val_unseen or train (scored splits)")
    p.add_argument("--out", help="write the results JSON (official format) here")
    p.add_argument("--batch", type=E.bounded(int, 1), default=100)
    p.add_argument("--limit", type=E.bounded(int, 0), default=0, help="only the first N instructions (0: all)")
    p.add_argument("--data-dir", default="", help="R2R data (default: $R2R_DATA, else ./data/r2r)")
    p.add_argument("--features", help="override the model's feature source (e.g. resnet:PATH elsewhere)")
    args = p.parse_args(argv)
    try:
        if args.out:
            E.check_output(args.out, [args.model])
        params, meta = load(args.model)
        features = args.features or meta["config"]["features"]
        world, episodes, _ = E.load(args.data_dir or None, args.split, features, vocab=meta["vocab"], log=E.progress)
        need(world.feature_dim == meta["feature_dim"], args.model, "feature dimension %d; %s gives %d"
             % (meta["feature_dim"], features, world.feature_dim))
        t0 = time.time()
        metrics, results = evaluate(params, meta["config"], world, episodes, args.batch, args.limit)
        dt, name = time.time() - t0, "%s %s" % (os.path.basename(args.model), args.split)
        print("%s: %d episodes in %.1f s (%.0f episodes/s)" % (name, len(results), dt, len(results) / dt))
        if args.out:
            E.write_json(args.out, results)
        print(E.metrics_table({name: metrics}))
        print(json.dumps(metrics))
        sys.stdout.flush()  # here, not at exit: a reader that has gone (| head) is answered by cli_exit
    except (E.DataError, KeyboardInterrupt, BrokenPipeError) as err:
        return E.cli_exit(err)
    return 0


if __name__ == "__main__":
    sys.exit(main())

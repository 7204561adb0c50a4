"""Greedy RPA inference in pure NumPy, from the weights that `python rpa.py export CKPT OUT.npz` writes.

The complete agent of rpa.py (Wang, Xiong, Wang and Wang, ECCV 2018), with no torch anywhere in the import
chain: language encoder, recurrent policy with attention, and for an RPA model the frozen environment
model, the J look-ahead rollouts of depth M, the trajectory encoder and the action predictor. Each module
is a pure function over its own dict of arrays, keyed as its `state_dict` (`params["policy"]["lstm"]
["weight_ih"]` is `policy.lstm.weight_ih`), in torch's layout (`x @ W.T + b`, LSTM gates i, f, g, o), so
the export needs no transposes and this file reads line by line next to rpa.py.

    python infer_numpy.py MODEL.npz --split val_unseen [--out results.json] [--batch 100]

Shape legend (as rpa.py): B batch, L words, H hidden, F state features, J look-ahead rollouts, M look-ahead
depth, A actions (6), T steps, K rows per episode (1 on the model-free path, J in imagination).
"""
import argparse
import json
import math
import os
import sys
import time
import zipfile

import numpy as np

import env_r2r as E

EXPORT_FORMAT = 1  # rpa.EXPORT_FORMAT, repeated here because importing rpa would import torch
A = E.N_ACTIONS
START = A  # the <start> token of the previous-action embedding
PHASES = ("xe", "rl", "rpa")


# ----------------------------------------------------------------------------------------------------------
# Layers


def linear(p, x):
    """nn.Linear: [..., in] -> [..., out]. Flattened to one 2-D matmul: NumPy runs a 3-D @ 2-D product as
    one small product per leading index, many times slower."""
    y = x.reshape(-1, x.shape[-1]) @ p["weight"].T + p["bias"]
    return y.reshape(*x.shape[:-1], y.shape[-1])


def relu(x):
    return np.maximum(x, 0)


def sigmoid(x):
    """1 / (1 + exp(-x)), written through tanh: the same values to float32 rounding, no overflow, and faster."""
    return 0.5 * np.tanh(0.5 * x) + 0.5


def softmax(x):
    e = np.exp(x - x.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def lstm_step(xw, h, m, w_hh, b_hh):
    """One LSTM step in torch's gate order (i, f, g, o). xw = x @ W_ih^T + b_ih is the input's share, which
    the language encoder computes for all words at once. [N, 4H], [N, H], [N, H] -> h, m [N, H]."""
    H = h.shape[-1]
    gates = xw + (h @ w_hh.T + b_hh)  # (N, 4H)
    i, f, o = sigmoid(gates[:, :H]), sigmoid(gates[:, H: 2 * H]), sigmoid(gates[:, 3 * H:])  # (N, H)
    m = f * m + i * np.tanh(gates[:, 2 * H: 3 * H])  # (N, H)
    return o * np.tanh(m), m


def lstm_cell(p, x, h, m):
    """nn.LSTMCell: [N, in], [N, H], [N, H] -> h, m [N, H]."""
    return lstm_step(x @ p["weight_ih"].T + p["bias_ih"], h, m, p["weight_hh"], p["bias_hh"])


# ----------------------------------------------------------------------------------------------------------
# Modules: one per box of the paper's Figure 2, as in rpa.py


def language_encoder(p, instr, lengths):
    """Sec. 3.2: word features w_i = tanh(W_proj LSTM(embed(x))_i).

    instr (B, L) token ids, lengths (B,) -> (w (B, L, H), w^T (B, H, L), mask (B, L)).
    """
    lstm, emb = p["lstm"], p["embedding"]["weight"]  # emb (V, word_emb), V words in the vocabulary
    # embed, then W_ih: the rows of emb @ W_ih^T, one matmul over the V words rather than the B x L of the batch
    table = emb @ lstm["weight_ih_l0"].T + lstm["bias_ih_l0"]  # (V, 4 enc_hidden)
    xw = table[instr]  # (B, L, 4 enc_hidden)
    B, L = instr.shape
    h = m = np.zeros((B, lstm["weight_hh_l0"].shape[1]), np.float32)  # (B, enc_hidden)
    out = np.empty((B, L, h.shape[1]), np.float32)  # (B, L, enc_hidden)
    for t in range(L):  # padding lies after the words, so it never reaches them
        h, m = lstm_step(xw[:, t], h, m, lstm["weight_hh_l0"], lstm["bias_hh_l0"])
        out[:, t] = h
    words = np.tanh(linear(p["proj"], out))  # (B, L, H)
    mask = np.arange(L)[None] < lengths[:, None]  # (B, L)
    return words, np.ascontiguousarray(words.transpose(0, 2, 1)), mask


def attend(h, text):
    """Sec. 3.2 attention: e_{t,i} = h_{t-1}^T w_i, alpha = softmax(e), c_t = sum_i alpha_i w_i.

    h (B, K, H) attends over the words of text = (w (B, L, H), w^T (B, H, L), mask (B, L)) -> c (B, K, H).
    """
    words, words_t, mask = text  # the transposed copy makes h @ w^T one batched matmul, as torch.bmm
    e = np.where(mask[:, None, :], h @ words_t, np.float32(-np.inf))  # (B, K, L)
    return softmax(e) @ words  # (B, K, H)


def policy_step(p, text, s, a_prev, h, m):
    """RecurrentPolicy.step: text, s (B, K, F), a_prev (B, K), h and m (B, K, H) -> [h_t; c_t] (B, K, 2H), h, m."""
    B, K, H = h.shape
    c = attend(h, text)  # (B, K, H)
    x = np.concatenate([c, s, p["action_embedding"]["weight"][a_prev]], -1)  # (B, K, H + F + action_emb)
    h, m = lstm_cell(p["lstm"], x.reshape(B * K, -1), h.reshape(B * K, H), m.reshape(B * K, H))  # (B K, H)
    h, m = h.reshape(B, K, H), m.reshape(B, K, H)  # (B, K, H)
    return np.concatenate([h, c], -1), h, m  # (B, K, 2H)


def policy_head(p, feat):
    """RecurrentPolicy.head: Linear-Tanh-Linear, [..., 2H] -> [..., A]."""
    return linear(p["head"]["2"], np.tanh(linear(p["head"]["0"], feat)))


def environment_model(p, s, a, residual=False):
    """Sec. 3.3: s (..., F), a (...) -> s_{t+1} (..., F), r_t (...); s broadcasts against a. s_{t+1} comes
    through a sigmoid, or with env_residual is s plus f_transition's linear output.

    f_proj reads [s, embed(a)]. As W [s; e_a] = W_s s + (W_a E)[a], the action's share is a lookup in a table
    of A rows, and a state paired with J actions has its share computed once, not J times.
    """
    proj, F = p["proj"]["0"], s.shape[-1]
    by_action = p["action_embedding"]["weight"] @ proj["weight"][:, F:].T  # (A, env_proj)
    z = relu(linear({"weight": proj["weight"][:, :F], "bias": proj["bias"]}, s) + by_action[a])  # (..., env_proj)
    tr, rw = p["transition"], p["reward"]
    out = linear(tr["4"], relu(linear(tr["2"], relu(linear(tr["0"], z)))))  # (..., F)
    s1 = s + out if residual else sigmoid(out)  # (..., F)
    return s1, linear(rw["2"], relu(linear(rw["0"], z)))[..., 0]  # (..., F), (...)


def look_ahead(params, cfg, text, s, h, m):
    """Agent.look_ahead, Sec. 3.3, Algorithm 1 lines 10-16: J imagined rollouts of depth M from s_t.

    The j-th rollout starts with action j; the look-ahead policy (greedy, no forward mask) picks the next
    actions; all B x J rollouts run as one batch. s (B, F), h and m (B, H) the look-ahead policy's state
    -> tau (B, J * traj_hidden).
    """
    B, J = s.shape[0], cfg["J"]
    policy = params["policy"] if cfg["share_lookahead"] else params["lookahead_policy"]
    a = np.broadcast_to(np.arange(J), (B, J))  # (B, J)
    s_j = s[:, None]  # (B, 1, F): the J rollouts start from the same state
    h, m = np.broadcast_to(h[:, None], (B, J, h.shape[-1])), np.broadcast_to(m[:, None], (B, J, m.shape[-1]))  # (B, J, H)
    states, rewards = [], []
    for d in range(cfg["depth"]):
        s_j, r_j = environment_model(params["env_model"], s_j, a, cfg.get("env_residual", False))  # (B, J, F), (B, J)
        states.append(s_j)
        rewards.append(r_j)
        if d + 1 < cfg["depth"]:
            feat, h, m = policy_step(policy, text, s_j, a, h, m)  # (B, J, 2H)
            a = policy_head(policy, feat).argmax(-1)  # (B, J)
    x = np.concatenate([np.stack(states, 2), np.stack(rewards, 2)[..., None]], -1)  # (B, J, M, F + 1)
    tau = c = np.zeros((B * J, cfg["traj_hidden"]), np.float32)  # (B J, traj_hidden)
    for d in range(cfg["depth"]):  # the trajectory encoder reads the imagined steps in time order
        tau, c = lstm_cell(params["traj_encoder"], x[:, :, d].reshape(B * J, -1), tau, c)  # (B J, traj_hidden)
    return tau.reshape(B, J * cfg["traj_hidden"])  # (B, J traj_hidden): [tau_1 .. tau_J]


def predictor(p, x):
    """The action predictor over [tau_1 .. tau_J, h_t, c_t]: (B, J traj_hidden + 2H) -> (B, A)."""
    return linear(p["4"], relu(linear(p["2"], relu(linear(p["0"], x)))))


# ----------------------------------------------------------------------------------------------------------
# Greedy rollout and evaluation on R2RBatch


def rollout(params, cfg, env, obs):
    """rpa.rollout in greedy mode: one batch of episodes, at most max_steps actions, the forward logit
    masked where forward is not available. Returns logits (T, B, A) and actions (T, B)."""
    is_rpa = "env_model" in params
    text = language_encoder(params["encoder"], obs["instr"], obs["instr_len"])  # (B, L, H), (B, H, L), (B, L)
    B, H = text[0].shape[0], cfg["hidden"]
    h = m = np.zeros((B, 1, H), np.float32)  # (B, 1, H)
    a_prev = np.full((B, 1), START)  # (B, 1)
    separate = is_rpa and not cfg["share_lookahead"]
    if separate:  # the frozen look-ahead policy keeps its own state along the real trajectory
        la_text = language_encoder(params["lookahead_encoder"], obs["instr"], obs["instr_len"])  # as text
        la_h = la_m = h  # (B, 1, H)
    all_logits, actions = [], []
    for t in range(cfg["max_steps"]):
        if obs["ended"].all():
            break
        s = obs["feature"].astype(np.float32, copy=False)[:, None]  # (B, 1, F)
        feat, h, m = policy_step(params["policy"], text, s, a_prev, h, m)  # (B, 1, 2H)
        feat = feat[:, 0]  # (B, 2H)
        if is_rpa:
            if separate:
                _, la_h, la_m = policy_step(params["lookahead_policy"], la_text, s, a_prev, la_h, la_m)  # (B, 1, H)
                tau = look_ahead(params, cfg, la_text, s[:, 0], la_h[:, 0], la_m[:, 0])  # (B, J traj_hidden)
            else:
                tau = look_ahead(params, cfg, text, s[:, 0], h[:, 0], m[:, 0])  # (B, J traj_hidden)
            logits = predictor(params["predictor"], np.concatenate([tau, feat], -1))  # (B, A)
            if cfg.get("predictor_residual", False):
                logits = logits + policy_head(params["policy"], feat)  # (B, A)
        else:
            logits = policy_head(params["policy"], feat)  # (B, A)
        no_fwd = ~obs["can_forward"][:, None] & (np.arange(A) == E.FORWARD)  # (B, A)
        logits = np.where(no_fwd, np.float32(-1e9), logits)  # (B, A)
        a = np.where(obs["ended"], E.STOP, logits.argmax(-1))  # (B,)
        all_logits.append(logits)
        actions.append(a)
        obs = env.step(a)
        a_prev = a[:, None]
    return np.stack(all_logits), np.stack(actions)  # (T, B, A), (T, B)


def evaluate(params, cfg, world, episodes, batch_size, limit=0):
    """Greedy decoding over the episodes (the first `limit` when > 0), as rpa.evaluate: (metrics, results)."""
    episodes = episodes.first(limit)
    env = E.R2RBatch(world, episodes, batch_size, max_steps=cfg["max_steps"])
    results = []
    for s in range(0, len(episodes), batch_size):
        obs = env.reset(np.arange(s, min(s + batch_size, len(episodes))))
        rollout(params, cfg, env, obs)
        results += env.trajectories()
    metrics, _ = E.score(world, episodes, results)
    return metrics, results


# ----------------------------------------------------------------------------------------------------------
# Loading an export: every key, shape and the format version checked before anything runs


def expected_shapes(meta):
    """{state_dict key: shape} of the agent that meta (phase, config, vocab, feature_dim) describes."""
    c, V, F = meta["config"], len(meta["vocab"]), meta["feature_dim"]
    Wd, Eh, H, ae, T = c["word_emb"], c["enc_hidden"], c["hidden"], c["action_emb"], c["traj_hidden"]

    def lstm(n_in, n, suffix=""):
        return {"weight_ih" + suffix: (4 * n, n_in), "weight_hh" + suffix: (4 * n, n), "bias_ih" + suffix: (4 * n,),
                "bias_hh" + suffix: (4 * n,)}

    def lin(name, n_in, n_out):
        return {name + ".weight": (n_out, n_in), name + ".bias": (n_out,)}

    def prefix(p, d):
        return {p + "." + k: v for k, v in d.items()}

    encoder = {"embedding.weight": (V, Wd), **prefix("lstm", lstm(Wd, Eh, "_l0")), **lin("proj", Eh, H)}
    policy = {"action_embedding.weight": (A + 1, ae), **prefix("lstm", lstm(H + F + ae, H)),
              **lin("head.0", 2 * H, H), **lin("head.2", H, A)}
    shapes = {**prefix("encoder", encoder), **prefix("policy", policy)}
    if meta["phase"] == "rpa":
        env_model = {"action_embedding.weight": (A, c["env_action_emb"]),
                     **lin("proj.0", F + c["env_action_emb"], c["env_proj"]), **lin("transition.0", c["env_proj"], 256),
                     **lin("transition.2", 256, 512), **lin("transition.4", 512, F), **lin("reward.0", c["env_proj"], 256),
                     **lin("reward.2", 256, 1)}
        shapes.update(prefix("env_model", env_model))
        if not c["share_lookahead"]:
            shapes.update({**prefix("lookahead_encoder", encoder), **prefix("lookahead_policy", policy)})
        shapes.update(prefix("traj_encoder", lstm(F + 1, T)))
        shapes.update(prefix("predictor", {**lin("0", c["J"] * T + 2 * H, 512), **lin("2", 512, 256), **lin("4", 256, A)}))
    return shapes


CONFIG_INTS = ("word_emb", "enc_hidden", "hidden", "action_emb", "env_action_emb", "env_proj", "traj_hidden", "J",
               "depth", "max_steps")


def check_meta(meta, path):
    """Raise DataError unless meta is what rpa.export writes, of format EXPORT_FORMAT."""
    if not isinstance(meta, dict):
        raise E.DataError("%s: __meta__ is not a JSON object" % path)
    if meta.get("format") != EXPORT_FORMAT:
        raise E.DataError("%s has export format %r; this infer_numpy.py reads format %d (re-export it with "
                          "the matching rpa.py)" % (path, meta.get("format"), EXPORT_FORMAT))
    missing = [k for k in ("phase", "config", "vocab", "feature_dim", "iteration") if k not in meta]
    if missing:
        raise E.DataError("%s: __meta__ lacks %s" % (path, ", ".join(missing)))
    if meta["phase"] not in PHASES:
        raise E.DataError("%s: phase %r; expected %s" % (path, meta["phase"], " or ".join(PHASES)))
    c = meta["config"]
    if not isinstance(c, dict):
        raise E.DataError("%s: __meta__ config is not a JSON object" % path)
    for k in CONFIG_INTS:
        if not (isinstance(c.get(k), int) and not isinstance(c.get(k), bool) and c[k] >= 1):
            raise E.DataError("%s: config %s is %r; expected a positive integer" % (path, k, c.get(k)))
    if not isinstance(c.get("share_lookahead"), bool) or not isinstance(c.get("features"), str):
        raise E.DataError("%s: config needs share_lookahead (true or false) and features (a string)" % path)
    if not (1 <= c["J"] <= A - 1):
        raise E.DataError("%s: config J is %d; the look-ahead has 1 to %d rollouts" % (path, c["J"], A - 1))
    if not (isinstance(meta["vocab"], list) and meta["vocab"] and all(isinstance(w, str) for w in meta["vocab"])):
        raise E.DataError("%s: __meta__ vocab is not a list of words" % path)
    if not (isinstance(meta["feature_dim"], int) and meta["feature_dim"] >= 1):
        raise E.DataError("%s: __meta__ feature_dim is %r" % (path, meta["feature_dim"]))


def nest(flat):
    """{"policy.lstm.weight_ih": x} -> {"policy": {"lstm": {"weight_ih": x}}}: each module's arrays in one dict."""
    tree = {}
    for key, v in flat.items():
        *path, leaf = key.split(".")
        node = tree
        for part in path:
            node = node.setdefault(part, {})
        node[leaf] = v
    return tree


def check_array_sizes(path):
    """Refuse an .npz whose arrays claim more data than any export holds, or than the file holds, before NumPy
    allocates them: the sizes in the zip directory, then the shape in each array's header."""
    if not zipfile.is_zipfile(path):
        return  # np.load says what it is
    header = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
    with zipfile.ZipFile(path) as z:
        infos = z.infolist()
        total = sum(i.file_size for i in infos)
        if total > E.MAX_MODEL_BYTES:
            raise E.DataError("%s claims %.1f GB of arrays, far more than any export; refused" % (path, total / 1e9))
        for info in infos:
            try:
                with z.open(info) as fh:
                    version = np.lib.format.read_magic(fh)
                    shape, _, dtype = header[version](fh)
            except (KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
                raise E.DataError("%s: array %s has no .npy header of an export (%s)"
                                  % (path, info.filename, err)) from None
            if math.prod(shape) * dtype.itemsize > info.file_size:
                raise E.DataError("%s: array %s claims shape %s, more than the file holds; refused"
                                  % (path, info.filename, shape))


def load(path):
    """(params, meta) of an export: params nested by state_dict key, float32 and contiguous."""
    if not os.path.isfile(path):
        raise E.DataError("no model at %s" % path)
    E.check_size(path, E.MAX_MODEL_BYTES)
    check_array_sizes(path)
    try:
        f = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as err:
        raise E.DataError("%s is not an .npz of `rpa.py export` (%s)" % (path, str(err).splitlines()[0][:120])) from None
    if not isinstance(f, np.lib.npyio.NpzFile):
        raise E.DataError("%s is a single array, not an .npz of `rpa.py export`" % path)
    flat = {}
    with f:
        for k in f.files:
            try:
                flat[k] = f[k]
            except ValueError:  # np.load refuses object arrays when allow_pickle=False
                raise E.DataError("%s: array %r holds Python objects (pickled data); refused" % (path, k)) from None
            except (OSError, EOFError, zipfile.BadZipFile) as err:
                raise E.DataError("%s: array %r cannot be read (%s)" % (path, k, err)) from None
    if "__meta__" not in flat:
        raise E.DataError("%s has no __meta__: not an export of rpa.py" % path)
    raw = flat.pop("__meta__")
    try:
        if raw.dtype.kind != "U" or raw.ndim != 0:
            raise ValueError("not a string")
        meta = json.loads(str(raw[()]))
    except ValueError as err:
        raise E.DataError("%s: __meta__ is not a JSON string (%s)" % (path, err)) from None
    check_meta(meta, path)
    want = expected_shapes(meta)
    missing, unexpected = sorted(set(want) - set(flat)), sorted(set(flat) - set(want))
    if missing:
        raise E.DataError("%s: %d missing key(s) for a %s model, e.g. %s" % (path, len(missing), meta["phase"], missing[0]))
    if unexpected:
        raise E.DataError("%s: %d unexpected key(s) for a %s model with share_lookahead=%s, e.g. %s"
                          % (path, len(unexpected), meta["phase"], meta["config"]["share_lookahead"], unexpected[0]))
    for k, shape in want.items():
        if flat[k].shape != shape:
            raise E.DataError("%s: %s has shape %s; the config, vocabulary and feature_dim give %s"
                              % (path, k, tuple(flat[k].shape), shape))
        if flat[k].dtype.kind != "f":
            raise E.DataError("%s: %s has dtype %s; expected float32" % (path, k, flat[k].dtype))
    params = nest({k: np.ascontiguousarray(v, dtype=np.float32) for k, v in flat.items()})
    return params, meta


# ----------------------------------------------------------------------------------------------------------
# CLI


def main(argv=None):
    p = E.ArgParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", help="an .npz written by `python rpa.py export CKPT OUT.npz`")
    p.add_argument("--split", default="val_unseen", help="val_seen, val_unseen or train (scored splits)")
    p.add_argument("--out", help="write the results JSON (official format) here")
    p.add_argument("--batch", type=E.bounded(int, 1), default=100)
    p.add_argument("--limit", type=E.bounded(int, 0), default=0,
                   help="only the first N instructions of the split (0: all)")
    p.add_argument("--data-dir", default="", help="R2R data (default: $R2R_DATA, else ./data/r2r)")
    p.add_argument("--features", help="override the model's feature source (e.g. resnet:PATH elsewhere)")
    args = p.parse_args(argv)
    try:
        if args.out:
            E.check_output(args.out, [args.model])
        params, meta = load(args.model)
        cfg = meta["config"]
        features = args.features or cfg["features"]
        world, episodes, _ = E.load(args.data_dir or None, args.split, features, vocab=meta["vocab"], log=E.progress)
        if world.feature_dim != meta["feature_dim"]:
            raise E.DataError("%s has feature dimension %d; %s gives %d"
                              % (args.model, meta["feature_dim"], features, world.feature_dim))
        t0 = time.time()
        metrics, results = evaluate(params, cfg, world, episodes, args.batch, args.limit)
        dt = time.time() - t0
        name = "%s %s" % (os.path.basename(args.model), args.split)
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

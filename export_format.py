"""The export format that `rpa.py export` writes and infer_numpy.py reads, NumPy only: an .npz of every weight under
its state_dict key, plus __meta__ (a JSON string: format, phase, config, vocab, feature_dim, iteration); and the
loader that checks a file whole before any array is used (one line naming the file and the array at fault)."""
import functools
import json

import numpy as np

import util as U
from env_r2r import N_ACTIONS as A

EXPORT_FORMAT = 3  # 3: the layers named in the keys (policy.head.fc1), as the plain modules of rpa.py

SIZES = ("word_emb", "enc_hidden", "hidden", "action_emb", "env_action_emb", "env_proj", "traj_hidden", "J", "depth",
         "max_steps")  # the config's positive integers that infer_numpy.py reads


def shapes(phase, c, V, F):
    """{state_dict key: shape} of the agent that rpa.py builds for this phase, config c, V words and F features."""
    def linear(k, n_in, n_out):
        return {k + ".weight": (n_out, n_in), k + ".bias": (n_out,)}

    def lstm(k, n_in, n, sfx=""):
        return {k + ".weight_ih" + sfx: (4 * n, n_in), k + ".weight_hh" + sfx: (4 * n, n),
                k + ".bias_ih" + sfx: (4 * n,), k + ".bias_hh" + sfx: (4 * n,)}
    H, T, P, e = c["hidden"], c["traj_hidden"], c["env_proj"], "lookahead.env_model."
    want = {"encoder.embedding.weight": (V, c["word_emb"]),
            **lstm("encoder.lstm", c["word_emb"], c["enc_hidden"], "_l0"),
            **linear("encoder.proj", c["enc_hidden"], H), "policy.action_embedding.weight": (A + 1, c["action_emb"]),
            **lstm("policy.lstm", H + F + c["action_emb"], H), **linear("policy.head.fc1", 2 * H, H),
            **linear("policy.head.fc2", H, A)}
    if phase == "rpa":  # Appendix B's sizes, as rpa.py
        want.update({e + "action_embedding.weight": (A, c["env_action_emb"]),
                     **linear(e + "proj", F + c["env_action_emb"], P), **linear(e + "transition.fc1", P, 256),
                     **linear(e + "transition.fc2", 256, 512), **linear(e + "transition.fc3", 512, F),
                     **linear(e + "reward.fc1", P, 256), **linear(e + "reward.fc2", 256, 1),
                     **lstm("lookahead.traj_encoder", F + 1, T), **linear("predictor.fc1", c["J"] * T + 2 * H, 512),
                     **linear("predictor.fc2", 512, 256), **linear("predictor.fc3", 256, A)})
    return want


def load(path):
    """(params, meta) of an export: its float32 arrays nested by state_dict key, each checked against the shape rpa.py
    gives it and for finite values. A bad file is one line naming it, and the array at fault."""
    def need(ok, why):
        if not ok:
            raise U.DataError("%s: %s" % (path, why))
    flat = U.read_npz(path, "an export of rpa.py")
    try:
        meta = json.loads(str(flat.pop("__meta__")[()]))
    except (KeyError, ValueError) as err:
        raise U.DataError("%s: no __meta__ JSON, not an export of rpa.py (%s)" % (path, err)) from None
    fmt = meta.get("format") if isinstance(meta, dict) else None
    need(fmt == EXPORT_FORMAT, "export format %r; this infer_numpy.py reads format %d (re-export it with the "
         "matching rpa.py)" % (fmt, EXPORT_FORMAT))
    c = meta["config"] if isinstance(meta.get("config"), dict) else {}
    config_ok = (bool(c) and all(type(c.get(k)) is int and c[k] > 0 for k in SIZES) and c["J"] < A
                 and all(type(c.get(k)) is bool for k in ("env_residual", "predictor_residual"))
                 and c.get("imagination") in ("learned", "untrained", "zeros") and isinstance(c.get("features"), str))
    bad = [k for k, ok in {"phase": meta.get("phase") in ("xe", "rl", "rpa"), "vocab": U.is_list_of(meta.get("vocab"), str),
                           "feature_dim": type(meta.get("feature_dim")) is int, "config": config_ok}.items() if not ok]
    need(not bad, "__meta__ lacks or has a bad %s" % ", ".join(bad))
    want = shapes(meta["phase"], c, len(meta["vocab"]), meta["feature_dim"])
    missing, unexpected = sorted(set(want) - set(flat)), sorted(set(flat) - set(want))
    need(not missing + unexpected, "%d missing and %d unexpected key(s) for a %s model, e.g. %s"
         % (len(missing), len(unexpected), meta["phase"], (missing + unexpected + [""])[0]))
    params = {}
    for key, v in flat.items():  # "policy.lstm.weight_ih" -> params["policy"]["lstm"]["weight_ih"]
        need(v.shape == want[key] and v.dtype.kind == "f", "%s is %s %s; its config, vocabulary and feature_dim "
             "need float %s" % (key, v.dtype, v.shape, want[key]))
        need(np.isfinite(v).all(), "%s holds NaN or infinite values" % key)
        *parents, leaf = key.split(".")
        functools.reduce(lambda node, k: node.setdefault(k, {}), parents, params)[leaf] = v.astype(np.float32)
    return params, meta

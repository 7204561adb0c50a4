"""The plumbing of rpa.py's runs: config checks and flags, checkpoints and their checks (rpa.checkpoint builds the
dict), run folders with their lock, log, progress line and random states, the data a run loads, the environment
model's validation figures, and rpa.py's command line: its parser, eval's jobs and loop, export's checks.

Every check of what a user gives (flags, checkpoints, folders) is here, at the edge, so that rpa.py holds the
method alone. A user's mistake is an env_r2r.DataError: one line and exit 2 from every command.
"""
import argparse
import ast
import dataclasses
import fcntl
import hashlib
import inspect
import io
import json
import math
import os
import pickle
import textwrap
import time
import warnings

import numpy as np
import torch

import env_r2r as E
from infer_numpy import EXPORT_FORMAT

PHASES = ("xe", "rl", "envmodel", "rpa")
POLICY_PHASES = ("xe", "rl", "rpa")
CHOICES = {"feedback": ("teacher", "sample"), "reward": ("global", "success", "discounted", "discounted_success"),
           "device": ("auto", "cpu", "cuda"), "imagination": ("learned", "untrained", "zeros")}
MAX_ITERS, MAX_SIZE = 10 ** 7, 1 << 14
# (low, high) of each number a user may set: sensible bounds, said in the message
BOUNDS = {"seed": (0, 2 ** 32 - 1), "batch_size": (1, 10 ** 4), "max_steps": (1, 1000), "iters": (1, MAX_ITERS),
          "env_iters": (1, MAX_ITERS), "val_every": (1, MAX_ITERS), "ckpt_every": (1, MAX_ITERS),
          "val_max": (0, MAX_ITERS), "J": (1, E.N_ACTIONS - 1), "depth": (1, 20), "lr": (1e-12, 1),
          "env_lr": (1e-12, 1), "weight_decay": (0, 1), "clip": (1e-6, 1e6), "gamma": (0, 1), "p_human": (0, 1),
          "dropout": (0, 0.99), "env_dropout": (0, 0.99), "w_sl_floor": (0, 1), "w_sl_T": (1e-6, 1e9),
          "success_reward": (-1e6, 1e6), "reward_loss_weight": (0, 1e6), "progress_weight": (0, 1e6),
          "val_last_k": (0, 1000), "val_last_every": (1, MAX_ITERS),
          **{k: (1, MAX_SIZE) for k in ("word_emb", "enc_hidden", "hidden", "action_emb", "env_action_emb",
                                        "env_proj", "traj_hidden")}}


# ----------------------------------------------------------------------------------------------------------
# Config: one check, for flags and checkpoints alike


def field_types(cfg):
    """{Config field: its type (bool, int, float or str)} of a Config class or instance."""
    return {f.name: f.type for f in dataclasses.fields(cfg)}


def validate(cfg):
    """A config value out of range is a user's mistake: one line, before anything is written."""
    for k, allowed in CHOICES.items():
        if getattr(cfg, k) not in allowed:
            raise E.DataError("--%s %s: choose from %s" % (k.replace("_", "-"), getattr(cfg, k), ", ".join(allowed)))
    for name, (lo, hi) in BOUNDS.items():
        x = getattr(cfg, name)
        if not math.isfinite(x):
            raise E.DataError("--%s %s: not a finite number" % (name.replace("_", "-"), x))
        if not lo <= x <= hi:
            raise E.DataError("--%s %s is out of range (%s to %s)" % (name.replace("_", "-"), x, lo, hi))
    return cfg


def checked_config(config_cls, presets, preset, overrides):
    """The preset's Config with the overrides, validated."""
    if preset not in presets:
        raise E.DataError("unknown preset %r; choose from %s" % (preset, ", ".join(presets)))
    bad = set(overrides) - set(field_types(config_cls))
    if bad:
        raise E.DataError("unknown config field %s" % ", ".join(sorted(bad)))
    return validate(config_cls(**{**presets[preset], **overrides}))


def config_from(ckpt, config_cls, path="checkpoint"):
    """The Config a checkpoint carries, each field checked for its name and type, then validated as the flags."""
    types = field_types(config_cls)
    for k, v in ckpt["config"].items():
        kind = types.get(k)
        if kind is None:
            raise E.DataError("%s: its config has an unknown field %r" % (path, k))
        ok = isinstance(v, (int, float)) if kind is float else isinstance(v, kind)
        if not ok or (kind is not bool and isinstance(v, bool)):
            raise E.DataError("%s: its config field %s is %r, not a%s %s" % (
                path, k, v, "n" if kind is int else "", kind.__name__))
    try:
        return validate(config_cls(**ckpt["config"]))
    except E.DataError as err:
        raise E.DataError("%s: its config is invalid: %s" % (path, err)) from None


def field_docs(config_cls):
    """The one-line docstring under each Config field, for --help."""
    body, docs = ast.parse(textwrap.dedent(inspect.getsource(config_cls))).body[0].body, {}
    for a, b in zip(body, body[1:]):
        if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant):
            docs[a.target.id] = b.value.value
    return docs


def parse_bool(s):
    if s.lower() in ("1", "true", "yes", "0", "false", "no"):
        return s.lower() in ("1", "true", "yes")
    raise argparse.ArgumentTypeError("%r is not a boolean (true or false)" % s)


def add_config_flags(p, config_cls):
    docs = field_docs(config_cls)
    for f in dataclasses.fields(config_cls):
        p.add_argument("--" + f.name.replace("_", "-"), dest=f.name, type=parse_bool if f.type is bool else f.type,
                       default=None, help="%s (paper: %s)" % (docs.get(f.name, ""), f.default))


def config_overrides(args, config_cls):
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(config_cls) if getattr(args, f.name) is not None}


RUN_FILES = ("log.jsonl", "last.pt", "best.pt")  # what a run writes into its --out, beside .lock and temp files
TRAIN_SH_FILES = ("done.json", "done.json.tmp", "wall_s", "started", "inputs.json", "inputs.json.tmp")  # train.sh's
# The config fields that define a checkpoint's computation, which a run that loads it must share: the environment
# model of --envmodel (with env_language also its language encoder's sizes), the model-free path of --init.
ENVMODEL_FIELDS = ("features", "env_action_emb", "env_proj", "env_residual", "env_language")
LANGUAGE_FIELDS = ("word_emb", "enc_hidden", "hidden")
MODEL_FREE_FIELDS = ("features", "word_emb", "enc_hidden", "hidden", "action_emb")
# {Config field: the phases it means something for}, the budgets too (iters, env_iters); a field not here means
# something for every phase. Given for another phase it is a mistake (the phase would ignore it, and its checkpoint
# would say otherwise). The language sizes mean something for envmodel too when its model reads the instruction
# (env_language true): check_train_args.
PHASE_FIELDS = {"iters": POLICY_PHASES, "env_iters": ("envmodel",), "feedback": ("xe",),
                **{k: POLICY_PHASES for k in (*LANGUAGE_FIELDS, "action_emb", "dropout", "lr", "val_last_k",
                                              "val_last_every")},
                **{k: ("rl", "rpa") for k in ("reward", "gamma", "success_reward", "w_sl_floor", "w_sl_T", "progress",
                                              "progress_weight")},
                **{k: ("rpa",) for k in ("imagination", "J", "depth", "traj_hidden", "predictor_residual")},
                **{k: ("envmodel", "rpa") for k in ("env_action_emb", "env_proj", "env_residual", "env_language")},
                **{k: ("envmodel",) for k in ("env_lr", "env_dropout", "p_human", "reward_loss_weight")}}
# Config fields whose true infer_numpy.py does not implement, for the phases they mean something for: what it adds.
# An export of such a checkpoint is refused (infer_numpy.py would run another agent, or refuse the file's keys).
NOT_IN_NUMPY = {"env_language": "its environment model reads the instruction"}


def check_train_args(args, cfg):
    """What `rpa.py train` is given, beside its config: the checkpoints a phase needs; outputs that are none of
    its inputs nor inside them (env_r2r.check_output); and an --out that is new, empty or a run folder: a folder
    holding anything but the files of a run (RUN_FILES, .lock, temp files) and train.sh's is refused. A config flag
    given for a phase that ignores it (PHASE_FIELDS) is refused, and so is an --init or --envmodel checkpoint whose
    config defines another computation than this run's (MODEL_FREE_FIELDS, ENVMODEL_FIELDS): shapes alone can agree."""
    for k in config_overrides(args, type(cfg)):
        language = ("envmodel",) if k in LANGUAGE_FIELDS and cfg.env_language else ()  # its own encoder's sizes
        if args.phase not in PHASE_FIELDS.get(k, PHASES) + language:
            raise E.DataError("--%s means nothing for --phase %s (it is for --phase %s%s): leave it out"
                              % (k.replace("_", "-"), args.phase, " or ".join(PHASE_FIELDS[k]),
                                 ", or envmodel with --env-language true" if k in LANGUAGE_FIELDS else ""))
    if args.phase == "rpa" and cfg.imagination == "learned" and not args.envmodel:
        raise E.DataError("--phase rpa needs --envmodel CKPT (a trained environment model), or --imagination "
                          "untrained / zeros for the controls")
    if args.envmodel and (args.phase != "rpa" or cfg.imagination == "untrained"):
        raise E.DataError("--envmodel is for --phase rpa with --imagination learned or zeros")
    if args.init and args.phase not in ("rl", "rpa"):
        raise E.DataError("--init is for --phase rl or rpa")
    if args.init:
        check_same_config(args.init, "--init", cfg, MODEL_FREE_FIELDS, ("xe", "rl"))
    if args.envmodel:
        language = LANGUAGE_FIELDS if cfg.env_language else ()  # env_language must agree: this run's says if they count
        check_same_config(args.envmodel, "--envmodel", cfg, ENVMODEL_FIELDS + language, ("envmodel",))
    data_dir = E.resolve_data_dir(cfg.data_dir or None)
    reads = [args.init, args.envmodel, *E.inputs_of(data_dir, [cfg.features])]
    for name in (".lock", *RUN_FILES):
        E.check_output(os.path.join(args.out, name), reads, own=args.out, writes="a checkpoint")
    try:
        names = os.listdir(args.out) if os.path.isdir(args.out) else ()
    except OSError as err:
        raise E.DataError("cannot read the run directory %s: %s" % (args.out, err.strerror or err)) from None
    foreign = sorted(n for n in names if n not in (".lock", *RUN_FILES, *TRAIN_SH_FILES)
                     and not n.startswith(E.TMP_PREFIX))
    if foreign:
        shown = ", ".join(foreign[:3]) + (" and %d more" % (len(foreign) - 3) if len(foreign) > 3 else "")
        raise E.DataError("--out %s holds %s, which no run of rpa.py writes: not a run folder; choose a new or "
                          "empty --out" % (args.out, shown))


def check_same_config(path, flag, cfg, fields, phases):
    """The checkpoint at path (of one of phases) was made with this run's value of each of fields; else one line
    naming each that differs. ResNet features are compared by the file's content where the checkpoint records its
    sha256 (Run does, in its notes), so that the same file elsewhere agrees and other bytes at the same path do not;
    by their path where it does not (a checkpoint of before)."""
    ckpt = load_checkpoint(path, type(cfg), phases)
    theirs, notes = ckpt["config"], ckpt.get("notes") if isinstance(ckpt.get("notes"), dict) else {}
    recorded = notes.get(FEATURES_SHA256) if isinstance(notes.get(FEATURES_SHA256), str) else None
    show = lambda v: json.dumps(v)  # noqa: E731 (true, "geometry": as a flag or a config file writes them)
    bad = []
    for k in fields:
        if k == "features" and recorded and cfg.features.startswith("resnet:"):  # the file by its content
            here = features_digest(cfg.features)
            if here != recorded:
                bad.append("features %s sha256 %s (here %s sha256 %s)" % (show(theirs.get(k)), recorded[:12],
                                                                          show(cfg.features), here[:12]))
        elif theirs.get(k) != getattr(cfg, k):
            bad.append("%s %s (here %s)" % (k, show(theirs.get(k)), show(getattr(cfg, k))))
    if bad:
        raise E.DataError("%s %s was trained with %s: another computation than this run's; give this run its flags, "
                          "or another %s" % (flag, path, ", ".join(bad), flag))


FEATURES_SHA256 = "features_sha256"  # the notes key of a checkpoint trained on a resnet:PATH file: its sha256
_digests = {}  # (real path, device, inode, size, mtime): sha256, so that a file is read once per process


def features_digest(features):
    """The sha256 of the file of resnet:PATH features (a few GB: read once per file and process); None for the
    feature sources that are no file."""
    if not features.startswith("resnet:"):
        return None
    path = features[len("resnet:"):]
    try:
        st = os.stat(path)
        key = (os.path.realpath(path), st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)
        if key not in _digests:
            h = hashlib.sha256()
            with open(path, "rb") as f:
                for block in iter(lambda: f.read(1 << 20), b""):
                    h.update(block)
            _digests[key] = h.hexdigest()
    except OSError as err:
        raise E.DataError("cannot read the ResNet feature file %s: %s" % (path, err.strerror or err)) from None
    return _digests[key]


# ----------------------------------------------------------------------------------------------------------
# Checkpoints


def save_checkpoint(path, **ckpt):
    buf = io.BytesIO()
    torch.save(ckpt, buf)
    E.atomic_save(path, lambda f: f.write(buf.getvalue()))


def load_checkpoint(path, config_cls, phases=None, vocab=None, feature_dim=None):
    """A checkpoint of rpa.py, loaded as plain data and tensors (weights_only: no pickled code runs) and checked
    whole before use: phase, config, vocabulary, feature dimension and finite float weights, and where given
    that it was trained with this vocab and feature_dim. Anything else is a DataError naming the file."""
    if not os.path.isfile(path):
        raise E.DataError("no checkpoint at %s" % path)
    E.check_size(path, E.MAX_MODEL_BYTES)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a warning of torch's would come before our one line
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        raise E.DataError("checkpoint %s cannot be loaded safely: it is damaged or holds pickled Python objects "
                          "(refused, none of it run)" % path) from None
    except Exception:  # empty, truncated or not a torch file: whatever torch raises, the file is bad
        raise E.DataError("checkpoint %s cannot be loaded: it is empty, truncated or not a torch file" % path) from None
    problem = checkpoint_problem(ckpt)
    if problem:
        raise E.DataError("%s is not a checkpoint of rpa.py: %s" % (path, problem))
    if phases and ckpt["phase"] not in phases:
        raise E.DataError("%s is a %s checkpoint; expected %s" % (path, ckpt["phase"], " or ".join(phases)))
    config_from(ckpt, config_cls, path)
    if vocab is not None and (ckpt["vocab"] != vocab or ckpt["feature_dim"] != feature_dim):
        raise E.DataError("%s was trained with another vocabulary or feature dimension (%d, here %d)"
                          % (path, ckpt["feature_dim"], feature_dim))
    return ckpt


def checkpoint_problem(ckpt):
    """What keeps a loaded object from being a checkpoint of rpa.py, in words; None when nothing does."""
    if not isinstance(ckpt, dict) or ckpt.get("phase") not in PHASES:
        return "no phase (%s)" % ", ".join(PHASES)
    model = ckpt.get("model")
    if not (isinstance(model, dict) and all(isinstance(v, torch.Tensor) and v.is_floating_point() for v in model.values())):
        return "its model is not a dict of float tensors"
    for key, ok in (("config", isinstance(ckpt.get("config"), dict)),
                    ("vocab", E.is_list_of(ckpt.get("vocab"), str) and len(ckpt["vocab"]) > 0),
                    ("feature_dim", isinstance(ckpt.get("feature_dim"), int) and ckpt["feature_dim"] >= 1),
                    ("iteration", isinstance(ckpt.get("iteration"), int) and ckpt["iteration"] >= 0)):
        if not ok:
            return "its %s is missing or of the wrong kind" % key
    bad = [k for k, v in model.items() if not torch.isfinite(v).all()]
    if bad:
        return "%d weight tensor(s) hold NaN or infinite values, e.g. %s" % (len(bad), bad[0])
    return None


def load_weights(module, weights, path, strict=True):
    """module.load_state_dict(weights), weights that do not fit being a DataError naming the checkpoint."""
    try:
        module.load_state_dict(weights, strict=strict)
    except RuntimeError as err:
        lines = str(err).strip().splitlines()  # "Error(s) in loading state_dict for Agent:", then one line each
        detail = textwrap.shorten(lines[1] if len(lines) > 1 else lines[0], 200, placeholder=" ...")
        raise E.DataError("%s does not fit this config: %s" % (path, detail)) from None


def load_into(module, path, config_cls, phases, vocab, feature_dim, strict=True):
    """The weights of the checkpoint at path, checked, into module."""
    load_weights(module, load_checkpoint(path, config_cls, phases, vocab, feature_dim)["model"], path, strict)
    return module


def export(ckpt, path):
    """An .npz of every parameter under its state_dict key, plus __meta__: format, phase, config, vocabulary (and the
    ResNet file's sha256 where the checkpoint records it, so that the NumPy side can know its features by content)."""
    meta = {"format": EXPORT_FORMAT, "phase": ckpt["phase"], "config": ckpt["config"], "vocab": ckpt["vocab"],
            "feature_dim": ckpt["feature_dim"], "iteration": ckpt["iteration"]}
    digest = ckpt["notes"].get(FEATURES_SHA256) if isinstance(ckpt.get("notes"), dict) else None
    if isinstance(digest, str):
        meta[FEATURES_SHA256] = digest
    arrays = {k: v.detach().cpu().numpy() for k, v in ckpt["model"].items()}
    arrays["__meta__"] = np.array(json.dumps(meta))
    E.atomic_save(path, lambda f: np.savez(f, **arrays))
    return len(arrays) - 1


# ----------------------------------------------------------------------------------------------------------
# A run folder while one run owns it


class Run:
    """A run directory while one run owns it: its lock; resuming from last.pt (model, optimizer, random states,
    notes) when asked; log.jsonl (rows past a resumed checkpoint dropped; one whose rows up to it are not those of
    iterations 1 to its iteration, each once, refused); the progress line; and writing the
    checkpoints that rpa.py builds (rpa.checkpoint). `notes` is the run's bookkeeping kept in its checkpoints
    (best SR so far, the last validation, a resnet:PATH file's sha256: one of other bytes is refused on resume). rng:
    the phase's NumPy generator (the randomized teacher of environment model learning), or None where it draws none."""

    def __init__(self, *, out, phase, cfg, model, opt, env, total, rng=None, resume=False, quiet=False):
        self.out, self.phase, self.cfg, self.model, self.opt, self.env, self.rng = out, phase, cfg, model, opt, env, rng
        self.total, self.quiet = total, quiet
        last = os.path.join(out, "last.pt")
        if resume and not os.path.isfile(last):
            raise E.DataError("--resume: there is no %s to continue; start without --resume" % last)
        self.lock = lock_run_dir(out)
        try:
            if not resume and os.path.exists(last):
                raise E.DataError("%s exists; pass --resume to continue it, or choose a new --out" % last)
            if not resume:
                self.check_restart()
            self.start, self.notes = self.resume(last) if resume else (0, {})
            digest = features_digest(cfg.features)  # the ResNet file by its content, in every checkpoint's notes
            if digest and self.notes.setdefault(FEATURES_SHA256, digest) != digest:
                then = self.notes[FEATURES_SHA256]
                raise E.DataError("--resume: %s was trained on other features: %s holds other bytes now (sha256 %s, "
                                  "then %s); restore the file, or start afresh in a new --out"
                                  % (last, cfg.features[len("resnet:"):], digest[:12], then[:12]))
            self.log_path = os.path.join(out, "log.jsonl")
            rows = read_log(self.log_path, self.start) if self.start else []
            problem = resume and (log_problem(rows, self.start) if os.path.isfile(self.log_path) else "it is missing")
            if problem:  # resumed, its log would have gaps or repeats: what the report counts would be wrong
                raise E.DataError("--resume: %s does not match %s (iteration %d): %s; restore the log, or start "
                                  "afresh in a new --out" % (self.log_path, last, self.start, problem))
            E.atomic_save(self.log_path, lambda f: f.write("".join(json.dumps(r) + "\n" for r in rows).encode()))
        except BaseException:
            self.lock.close()
            raise
        self.t0 = time.time()

    def check_restart(self):
        """A start without --resume replaces the folder's log.jsonl and, at its first validation, best.pt: refused
        when either holds a run's work (a killed run's rows, an earlier run's best.pt) and no last.pt can resume
        it. train.sh clears its own stage folder of them before it reruns a stage killed before its first
        checkpoint."""
        held = [n for n in ("log.jsonl", "best.pt") if os.path.isfile(os.path.join(self.out, n))
                and (n == "best.pt" or os.path.getsize(os.path.join(self.out, n)) > 0)]
        if held:
            raise E.DataError("%s holds %s of another run and no last.pt to resume; starting afresh would replace "
                              "it: choose a new --out (or remove it yourself)" % (self.out, " and ".join(held)))

    def resume(self, last):
        """Load last.pt into the model, optimizer and random states, if it is a run of this phase and config:
        (start iteration, notes)."""
        ckpt = load_checkpoint(last, type(self.cfg))
        if ckpt["phase"] != self.phase:
            raise E.DataError("%s is of a --phase %s run; resume it with --phase %s, or choose a new --out"
                              % (last, ckpt["phase"], ckpt["phase"]))
        if ckpt["config"] != dataclasses.asdict(self.cfg):
            raise E.DataError("%s was written with another config; resume with the same flags or a new --out" % last)
        load_weights(self.model, ckpt["model"], last)
        try:
            self.opt.load_state_dict(ckpt["optimizer"])
            torch.set_rng_state(ckpt["rng"]["torch"])
            self.env.load_state_dict(ckpt["rng"]["env"])
            if self.rng is not None:  # a policy phase's last.pt of before issue 37 holds an unused one: ignored
                self.rng.bit_generator.state = ckpt["rng"]["numpy"]
            return ckpt["iteration"], dict(ckpt["notes"])
        except (KeyError, TypeError, ValueError, RuntimeError):
            raise E.DataError("%s holds no resumable state (optimizer, random states): not a last.pt" % last) from None

    def save(self, name, checkpoint):
        """Write the checkpoint (a dict, rpa.checkpoint) as out/name, atomically."""
        save_checkpoint(os.path.join(self.out, name), **checkpoint)

    def log(self, row, msg):
        """The row into log.jsonl, then the progress line of its iteration, msg."""
        with open(self.log_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        self.progress(row["iteration"], msg)

    def progress(self, it, msg):
        if self.quiet:
            return
        rate = (it - self.start) / max(time.time() - self.t0, 1e-9)
        eta = (self.total - it) / rate if rate > 0 else 0
        E.progress("\r[%s] %d/%d  %.2f it/s  ETA %dm%02ds  %s   "
                   % (self.phase, it, self.total, rate, eta // 60, eta % 60, msg))

    def done(self):
        if not self.quiet:
            E.progress("\n")
        self.lock.close()  # the directory is free for the next run


def lock_run_dir(out):
    """Create the run directory and lock it for this run: fcntl.flock on out/.lock, which the OS releases when
    the process ends, killed or not. A second run into the same directory is refused. Returns the held lock."""
    try:
        os.makedirs(out, exist_ok=True)
        lock = open(os.path.join(out, ".lock"), "a+")
    except OSError as err:
        raise E.DataError("cannot write the run directory %s: %s" % (out, err.strerror or err)) from None
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.seek(0)
        owner = lock.read().strip() or "?"
        lock.close()
        raise E.DataError("%s is in use by another run (process %s); wait for it to end, or choose a new --out"
                          % (out, owner)) from None
    lock.truncate(0)
    lock.write("%d\n" % os.getpid())
    lock.flush()
    return lock


def check_finite(it, terms, model):
    """After the optimizer step, before anything is saved: a non-finite loss or weight stops the run, so that no
    checkpoint ever holds one (those on disk are of earlier iterations, all finite)."""
    if not all(math.isfinite(v) for v in terms.values()):
        raise E.DataError("iteration %d: non-finite loss (%s); stopped before saving anything of it"
                          % (it, ", ".join("%s=%s" % kv for kv in terms.items())))
    if not torch.stack([torch.isfinite(p).all() for p in model.parameters()]).all():
        bad = [n for n, p in model.named_parameters() if not torch.isfinite(p).all()]
        raise E.DataError("iteration %d: the optimizer step left %d weight tensor(s) non-finite, e.g. %s (a learning "
                          "rate or loss weight too large?); stopped before saving anything of it"
                          % (it, len(bad), bad[0]))


@torch.no_grad()
def val_transitions(cfg, model, world, val_sets, device, transitions, predict):
    """The validation of environment model learning (rpa.train_envmodel): on the randomized teacher's transitions of
    each val split (rpa.teacher_transitions, a fixed seed, so that every validation sees the same ones) and the model's
    predictions of them (rpa.predict_transitions), l_transition and l_reward (Eqs. 7-8), beside two predictors that
    imagine nothing, the average next state of those transitions (mean_state) and a copy of the current state
    (copy_state), and the reward's variance (mean_reward, the l_reward of its mean); overall and per action."""
    model.eval()
    res = {}
    for name, ep in val_sets.items():
        env = E.R2RBatch(world, ep, cfg.batch_size, max_steps=cfg.max_steps)
        rng = np.random.default_rng(12345)
        n = len(ep) if cfg.val_max <= 0 else min(cfg.val_max, len(ep))
        batches = []  # per batch of episodes: s_t, a_t, s_{t+1}, r_t and the predicted s'_{t+1}, r'_t
        for start in range(0, n, cfg.batch_size):
            obs = env.reset(np.arange(start, min(start + cfg.batch_size, n)))
            batch = transitions(cfg, env, obs, rng)
            batches.append([*batch[:4], *(v.cpu().numpy() for v in predict(model, obs, batch, device))])
        s, a, s1, r, s_pred, r_pred = map(np.concatenate, zip(*batches))  # (N, F), (N,), (N, F), (N,), (N, F), (N,)
        err = {"model": ((s_pred - s1) ** 2).mean(1),  # (N,) squared error per transition
               "mean_state": ((s1.mean(0) - s1) ** 2).mean(1), "copy_state": ((s - s1) ** 2).mean(1)}
        res[name] = {"l_transition": float(err["model"].mean()),
                     "l_reward": float(((r_pred - r) ** 2).mean()), "mean_reward": float(r.var()),
                     "mean_state": float(err["mean_state"].mean()), "copy_state": float(err["copy_state"].mean()),
                     "per_action": {E.ACTIONS[k]: {**{p: float(e[a == k].mean()) for p, e in err.items()},
                                                   "n": int((a == k).sum())}
                                    for k in range(E.N_ACTIONS) if (a == k).any()}}
    model.train()
    return res


def validates(cfg, iteration):
    """Whether policy learning validates after this iteration: every val_every, at the end, and at the last
    val_last_k of iters - j * val_last_every (the study's measure: the mean of a stage's last K validations)."""
    left = cfg.iters - iteration
    return iteration % cfg.val_every == 0 or left == 0 or (
        left % cfg.val_last_every == 0 and left < cfg.val_last_k * cfg.val_last_every)


def pick_device(cfg):
    if cfg.device == "cuda" and not torch.cuda.is_available():
        raise E.DataError("--device cuda: no CUDA device here; use --device auto or cpu")
    return torch.device("cuda" if cfg.device in ("auto", "cuda") and torch.cuda.is_available() else "cpu")


def load_splits(cfg, splits, vocab=None, log=None):
    """One world over the scans of all splits: (world, {split: Episodes}, vocab)."""
    data_dir = E.resolve_data_dir(cfg.data_dir or None)
    tasks = {s: E.load_tasks(data_dir, s) for s in splits}
    vocab = vocab or E.build_vocab(E.load_tasks(data_dir, "train"))
    world = E.World(data_dir, {t["scan"] for ts in tasks.values() for t in ts}, cfg.features, log=log)
    return world, {s: E.Episodes(world, ts, vocab) for s, ts in tasks.items()}, vocab


# ----------------------------------------------------------------------------------------------------------
# rpa.py's command line: its parser; eval's flags, outputs, jobs and loop; export's checks


def command_line(config_cls, doc):
    """The parser of rpa.py: train (every Config field a flag, beside the run's own), eval and export."""
    p = E.ArgParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=E.ArgParser)
    t = sub.add_parser("train", help="train one phase", formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    t.add_argument("--phase", required=True, choices=PHASES)
    t.add_argument("--preset", default="cpu", help="paper | cpu | smoke: sizes and budget (flags override); "
                   "cpu, as train.sh, unless you name another")
    t.add_argument("--out", required=True, help="run directory: log.jsonl, last.pt, best.pt")
    t.add_argument("--init", help="rl / rpa: start the model-free path from this xe or rl checkpoint")
    t.add_argument("--envmodel", help="rpa: the trained environment model checkpoint (kept frozen)")
    t.add_argument("--resume", action="store_true", help="continue the run in --out from its last.pt")
    t.add_argument("--quiet", action="store_true", help="no progress line")
    add_config_flags(t, config_cls)
    add_eval_flags(sub.add_parser("eval", help="greedy evaluation of checkpoints; last line: the metrics JSON"))
    x = sub.add_parser("export", help="write a checkpoint's weights as .npz for infer_numpy.py")
    x.add_argument("ckpt")
    x.add_argument("out")
    return p


def add_eval_flags(e):
    e.add_argument("ckpt", nargs="+", help="one or more xe / rl / rpa checkpoints")
    e.add_argument("--split", default="val_unseen", help="one split, or several: val_seen,val_unseen")
    where = e.add_mutually_exclusive_group()
    where.add_argument("--out", help="one checkpoint and split: write the results JSON (official format) here")
    where.add_argument("--out-dir", help="write <run>_<ckpt>_<split>.results.json and .metrics.json here")
    e.add_argument("--batch", type=E.bounded(int, 1), default=100)
    e.add_argument("--limit", type=E.bounded(int, 0), default=0,
                   help="only the first N instructions of each split (0: all)")
    e.add_argument("--shuffle-instructions", action="store_true",
                   help="permute the instructions across episodes (seed 0): SR falls to random if the agent reads them;"
                        " --out-dir files end in .shuffled.metrics.json")
    e.add_argument("--data-dir", default="")
    e.add_argument("--features", help="override the checkpoints' feature source (e.g. resnet:PATH elsewhere)")
    e.add_argument("--device", default="auto")


def eval_outputs(args, path, split):
    """The (results, metrics) files that `rpa.py eval` writes for one checkpoint and split (None: not written)."""
    if args.out:
        return args.out, None
    if not args.out_dir:
        return None, None
    run, name = os.path.basename(os.path.dirname(os.path.abspath(path))), os.path.splitext(os.path.basename(path))[0]
    stem = os.path.join(args.out_dir, "%s_%s_%s%s" % (run, name, split, ".shuffled" if args.shuffle_instructions else ""))
    return stem + ".results.json", stem + ".metrics.json"


def eval_jobs(args, config_cls):
    """Every (path, checkpoint, config, split, episodes, world, outputs) that `rpa.py eval` runs, all of its
    inputs and outputs checked before the first: one world per feature source and vocabulary."""
    splits = args.split.split(",")
    if len(set(splits)) < len(splits):  # as load_tasks refuses it, before any checkpoint is evaluated twice
        raise E.DataError("--split %s names a split twice" % args.split)
    if args.out and (len(args.ckpt) > 1 or len(splits) > 1):
        raise E.DataError("--out takes one checkpoint and one split; use --out-dir for several")
    outs, seen = [o for c in args.ckpt for s in splits for o in eval_outputs(args, c, s) if o], set()
    for out in outs:
        if os.path.realpath(out) in seen:
            raise E.DataError("two of the checkpoints would write %s (same run folder and name); evaluate them "
                              "into separate --out-dir" % out)
        seen.add(os.path.realpath(out))
    ckpts = [load_checkpoint(c, config_cls, POLICY_PHASES) for c in args.ckpt]
    cfgs = [config_from(ckpt, config_cls, path) for path, ckpt in zip(args.ckpt, ckpts)]
    for cfg in cfgs:
        cfg.data_dir, cfg.device, cfg.features = args.data_dir, args.device, args.features or cfg.features
        validate(cfg)
    data_dir = E.resolve_data_dir(args.data_dir or None)  # what every job reads: checked against every output
    reads = [*args.ckpt, *E.inputs_of(data_dir, [cfg.features for cfg in cfgs])]
    for out in outs:
        E.check_output(out, reads)
    worlds = {}
    for path, ckpt, cfg in zip(args.ckpt, ckpts, cfgs):
        key = (cfg.features, tuple(ckpt["vocab"]))
        if key not in worlds:
            worlds[key] = load_splits(cfg, splits, ckpt["vocab"], log=E.progress)
        world, eps, _ = worlds[key]
        if world.feature_dim != ckpt["feature_dim"]:
            raise E.DataError("%s has feature dimension %d; %s gives %d"
                              % (path, ckpt["feature_dim"], cfg.features, world.feature_dim))
        for split in splits:
            ep = eps[split].shuffled() if args.shuffle_instructions else eps[split]
            yield path, ckpt, cfg, split, ep, world, eval_outputs(args, path, split)


def write_eval(outputs, results, metrics):
    for path, obj in zip(outputs, (results, metrics)):
        if path:
            E.write_json(path, obj)


def eval_command(args, config_cls, agent_from_checkpoint, evaluate):
    """rpa.py eval: each job of eval_jobs evaluated (rpa.evaluate) and written; then the table of metrics and, last
    line, their JSON (of the one job, or {checkpoint: {split: metrics}})."""
    table, last = {}, {}
    for path, ckpt, cfg, split, ep, world, outputs in eval_jobs(args, config_cls):
        model = agent_from_checkpoint(ckpt, path)
        device, t0 = pick_device(cfg), time.time()
        m, results = evaluate(model.to(device), world, ep, args.batch, device, args.limit)
        print("%s %s: %d episodes in %.1f s" % (path, split, len(results), time.time() - t0))
        write_eval(outputs, results, m)
        table["%s %s" % (path, split)] = last.setdefault(path, {})[split] = m
    print(E.metrics_table(table))
    print(json.dumps(next(iter(table.values())) if len(table) == 1 else last))


def export_command(path, out, config_cls, agent_from_checkpoint):
    """rpa.py export: the policy checkpoint at path, checked (its weights fit today's model, keys and shapes, and
    infer_numpy.py implements it), written as the .npz out. Returns what the command prints."""
    E.check_output(out, [path], own=os.path.dirname(os.path.abspath(path)), writes="an export")  # beside its checkpoint
    ckpt = load_checkpoint(path, config_cls, POLICY_PHASES)
    agent_from_checkpoint(ckpt, path)
    lacks = [k for k in NOT_IN_NUMPY if ckpt["config"].get(k) and ckpt["phase"] in PHASE_FIELDS[k]]
    if lacks:
        raise E.DataError("%s: %s (%s), which infer_numpy.py does not implement; evaluate it with rpa.py eval"
                          % (path, " and ".join(NOT_IN_NUMPY[k] for k in lacks), ", ".join(lacks)))
    return {"out": out, "arrays": export(ckpt, out), "phase": ckpt["phase"]}


def read_log(path, upto=None):
    """The rows of a run's log.jsonl ([] when there is no file), those past iteration `upto` left out when it is
    given, each row checked by row_problem (the one check of a row, for training's resume and the report alike). A
    torn last line (not JSON: a run killed while writing it, so past its last checkpoint) is dropped; any other line
    that is not a row is a E.DataError naming it."""
    if not os.path.isfile(path):
        return []
    E.check_size(path, E.MAX_JSON_BYTES)
    with open(path, errors="replace") as f:
        lines = [x for x in f.read().splitlines() if x.strip()]
    rows = []
    for k, line in enumerate(lines):
        try:
            row = json.loads(line)
        except (ValueError, RecursionError):
            if k == len(lines) - 1:
                break
            row = None
        problem = row_problem(row)
        if problem:
            raise E.DataError("%s, line %d, is not a row of the log: %s; repair or remove it" % (path, k + 1, problem))
        if upto is None or row["iteration"] <= upto:
            rows.append(row)
    return rows


def row_problem(row):
    """What keeps a parsed line of log.jsonl from being a row, in words; None when nothing does. A row is what rpa.py
    logs: a JSON object whose iteration is a positive integer (not a bool), every other value a finite number but
    val, {split: {name: number, per_action: {action: {name: number}}}} (check_finite stops a run before a NaN)."""
    if not isinstance(row, dict):
        return "not a JSON object"
    it = row.get("iteration")
    if type(it) is not int or it < 1:
        return "its iteration is %s, not a positive integer" % json.dumps(it)
    values = [(k, v) for k, v in row.items() if k not in ("iteration", "val")]
    val = row.get("val", {})
    if not (isinstance(val, dict) and all(isinstance(m, dict) for m in val.values())):
        return "its val is %s, not {split: {name: number}}" % json.dumps(val)[:40]
    for s, m in val.items():
        values += [("val.%s.%s" % (s, k), v) for k, v in m.items() if k != "per_action"]
        per = m.get("per_action", {})
        if not (isinstance(per, dict) and all(isinstance(e, dict) for e in per.values())):
            return "its val.%s.per_action is %s, not {action: {name: number}}" % (s, json.dumps(per)[:40])
        values += [("val.%s.per_action.%s.%s" % (s, a, k), v) for a, e in per.items() for k, v in e.items()]
    for name, x in values:
        if type(x) not in (int, float):  # a bool is no number here
            return "its %s is %s, not a number" % (name, json.dumps(x)[:40])
        if not math.isfinite(x):
            return "its %s is %s, not a finite number" % (name, x)
    return None


def log_problem(rows, last):
    """What keeps the rows of a log, those up to its last.pt's iteration `last`, from being the rows of iterations
    1 to last, once each and in order (as a run writes them), in words; None when nothing does."""
    for i, row in enumerate(rows, 1):
        it = row["iteration"]
        if it != i:
            return ("iteration %d has a second row" % it if it < i else "iteration %d has no row" % i)
    return None if len(rows) == last else "iteration %d has no row" % (len(rows) + 1)

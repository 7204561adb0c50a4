"""The edges of a run (issue 40, items 3 to 5): a train.sh stage knows what it was made from (inputs.json: the
features' content, its flags, its checkpoints) and one made from other inputs stops train.sh before any work; a
checkpoint is accepted by config, not by shape (--envmodel, --init), a flag meaningless for the phase is refused,
an ablation that would copy a row is skipped; log rows are bounded, and a log that does not match its last.pt
is refused on resume; a ResNet file is known by its content; an export infer_numpy.py cannot run is refused; Ctrl-C
while a command imports is one line. train.sh runs on test_train_sh's fake python; rpa.py in this process on the
synthetic data (each command in a child process for Ctrl-C)."""
import base64
import dataclasses
import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys

import numpy as np
import pytest
import torch

import rpa
from support import runs as R
from test_train_sh import ROOT, calls, fake, refused, snapshot, train_sh, trainings, until  # noqa: F401 (fake)

# the smoke preset's budgets (iters 4, env_iters 4) are its own: each flag means something for some phases only
SMOKE = ["--preset", "smoke", "--batch-size", "4", "--ckpt-every", "2", "--val-every", "2", "--quiet"]


def unlocked(top):
    """snapshot(top) but RUNS' lock file, which a refused train.sh opens and gives its process id."""
    return {p: v for p, v in snapshot(top).items() if not p.endswith(".train.sh.lock")}


def one_line(rc, capsys, says):
    err = [x for x in capsys.readouterr().err.splitlines() if x.strip() and not x.startswith("\r")]
    assert rc == 2 and len(err) == 1 and err[0].startswith("error: ") and says in err[0], (rc, err)


# ----------------------------------------------------------------------------------------------------------
# 3. A train.sh stage knows what it was made from


def test_a_stage_made_from_other_inputs_stops_train_sh_before_any_work(fake, synth_dir, tmp_path):
    """FEATURES=resnet:B/feat.tsv after resnet:A/feat.tsv (the same name, other bytes; the issue's case: every stage
    "done, skipped" and A's report): one line naming the first stage and --features, exit 2, no python call, every
    file as it was; B with A's bytes is A (the digest decides): nothing trains. A start checkpoint that changed
    (xe_sample/last.pt) stops it at rl, named by --init; so does a flag that changed (CONT_ITERS: rpa's --iters).
    Planted bugs caught: inputs.json with the file's name (FEATURES_ID=$FEATURES: B skipped every stage); the check
    before any work removed (every stage "done, skipped", exit 0); --init recorded by its path, not its sha256."""
    for folder, text in (("A", "features of A\n"), ("B", "features of B\n")):
        (tmp_path / folder).mkdir()
        (tmp_path / folder / "feat.tsv").write_text(text)
    runs = tmp_path / "runs"
    env = {"RUNS": str(runs), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]), "PRESET": "smoke",
           "FEATURES": "resnet:%s" % (tmp_path / "A" / "feat.tsv")}
    assert train_sh(env).returncode == 0
    run = runs / "smoke-resnet-feat-s0"
    made = json.loads((run / "rl" / "inputs.json").read_text())
    assert made["--features"].startswith("resnet sha256:") and made["--init"].startswith("sha256:")
    assert "--device" not in made and made["--phase"] == "rl"
    n, before = len(calls(fake[1])), unlocked(runs)
    p = train_sh(env, FEATURES="resnet:%s" % (tmp_path / "B" / "feat.tsv"))
    refused(p, "error: %s was made from other inputs (--features): remove the stage folder to retrain it"
            % (run / "xe_sample"))
    assert len(calls(fake[1])) == n and unlocked(runs) == before

    shutil.copy(tmp_path / "A" / "feat.tsv", tmp_path / "B" / "feat.tsv")  # B now holds A's features
    p = train_sh(env, FEATURES="resnet:%s" % (tmp_path / "B" / "feat.tsv"))
    assert p.returncode == 0 and "xe_sample: done, skipped" in p.stderr, p.stderr[-2000:]
    assert all(len(c) == 1 for c in trainings(fake[1]).values())  # nothing trained a second time

    (run / "xe_sample" / "last.pt").write_bytes(b"another start")
    n, before = len(calls(fake[1])), unlocked(runs)
    refused(train_sh(env), "%s was made from other inputs (--init)" % (run / "rl"))
    assert len(calls(fake[1])) == n and unlocked(runs) == before
    shutil.rmtree(run / "rl")
    for name in ("rpa", "rpa_zeros", "rpa_untrained", "rl_cont", "rpa_progress", "rpa_progress_zeros",
                 "rl_cont_progress"):  # made from the old rl: refused in turn
        refused(train_sh(env), "%s was made from other inputs (--init)" % (run / name))
        shutil.rmtree(run / name)
    assert train_sh(env).returncode == 0 and len(trainings(fake[1])["rl"]) == 2
    refused(train_sh(env, CONT_ITERS="5"), "%s was made from other inputs (--iters)" % (run / "rpa"))


def test_a_killed_stage_made_from_other_inputs_is_refused_and_an_older_one_is_kept(fake, synth_dir, tmp_path):
    """A stage killed after its checkpoint (rl: last.pt, inputs.json, no done.json) whose start changed: refused
    before any work, not resumed from the other start. A run folder of before inputs.json (none in its stages):
    every stage skipped, each line saying it is unchecked, nothing trained and no inputs.json written (the safe
    course: a finished training is a user's work). Planted bugs caught: check_inputs looking at done stages only
    (rl resumed); a stage without inputs.json refused (the older folder would be lost)."""
    runs = tmp_path / "runs"
    env = {"RUNS": str(runs), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]), "PRESET": "smoke",
           "JOBS": "1"}
    assert train_sh(env, FAKE_FAIL=r"^rpa.py train .*/rl( |$)").returncode == 7
    run = runs / "smoke-geometry-s0"
    assert (run / "rl" / "inputs.json").exists() and (run / "rl" / "last.pt").exists()
    (run / "xe_sample" / "last.pt").write_bytes(b"another start")
    n = len(calls(fake[1]))
    refused(train_sh(env), "%s was made from other inputs (--init)" % (run / "rl"))
    assert len(calls(fake[1])) == n

    shutil.rmtree(run / "rl")
    assert train_sh(env).returncode == 0
    for f in run.glob("*/inputs.json"):
        f.unlink()
    n = len(calls(fake[1]))
    p = train_sh(env)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "rl: done before train.sh recorded inputs (unchecked), skipped" in p.stderr
    assert not [c for c in calls(fake[1])[n:] if c[:2] == ["rpa.py", "train"]] and not list(run.glob("*/inputs.json"))


@pytest.mark.parametrize("preset, trained", [("smoke", False), ("paper", False), ("cpu", True)])
def test_ablation_predictor_is_skipped_where_it_would_copy_rpa(preset, trained, fake, synth_dir, tmp_path):
    """ABLATION=predictor on a preset whose RPA has the stand-alone predictor already (smoke, paper): one line, no
    rpa_plain trained or evaluated (the issue: a torch.equal copy of RPA reported as its own row); on cpu (the
    residual predictor) it trains. Planted bug caught: the skip removed (rpa_plain trained on smoke and paper)."""
    env = {"RUNS": str(tmp_path / "runs"), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]),
           "PRESET": preset, "ABLATION": "predictor"}
    p = train_sh(env)
    assert p.returncode == 0, p.stderr[-2000:]
    assert ("rpa_plain" in trainings(fake[1])) == trained
    evaluated = {a for c in calls(fake[1]) if c[:2] == ["rpa.py", "eval"] for a in c if "rpa_plain" in a}
    assert bool(evaluated) == trained
    skip = [x for x in p.stderr.splitlines() if "ABLATION=predictor: skipped" in x]
    assert len(skip) == (0 if trained else 1), p.stderr


# ----------------------------------------------------------------------------------------------------------
# 4. Compatibility by config, not by shape; a flag meaningless for the phase


MEANINGLESS = [("rl", ["--imagination", "zeros"], "--imagination means nothing for --phase rl"),
               ("xe", ["--env-language", "true"], "--env-language means nothing for --phase xe"),
               ("xe", ["--J", "3"], "--J means nothing for --phase xe"),
               ("rl", ["--predictor-residual", "true"], "--predictor-residual means nothing for --phase rl"),
               ("rl", ["--feedback", "teacher"], "--feedback means nothing for --phase rl"),
               ("rpa", ["--feedback", "sample"], "--feedback means nothing for --phase rpa"),
               ("xe", ["--reward", "global"], "--reward means nothing for --phase xe"),
               ("envmodel", ["--traj-hidden", "8"], "--traj-hidden means nothing for --phase envmodel"),
               ("rpa", ["--p-human", "0.5"], "--p-human means nothing for --phase rpa"),
               ("envmodel", ["--iters", "4"], "--iters means nothing for --phase envmodel (it is for --phase xe or rl"),
               ("xe", ["--env-iters", "4"], "--env-iters means nothing for --phase xe (it is for --phase envmodel)"),
               ("rpa", ["--env-iters", "4"], "--env-iters means nothing for --phase rpa"),
               ("envmodel", ["--lr", "0.01"], "--lr means nothing for --phase envmodel"),
               ("envmodel", ["--action-emb", "4"], "--action-emb means nothing for --phase envmodel"),
               ("envmodel", ["--dropout", "0.1"], "--dropout means nothing for --phase envmodel"),
               ("envmodel", ["--hidden", "8"], "--hidden means nothing for --phase envmodel (it is for --phase xe or "
                "rl or rpa, or envmodel with --env-language true)"),
               ("xe", ["--gamma", "0.5"], "--gamma means nothing for --phase xe"),
               ("xe", ["--success-reward", "2"], "--success-reward means nothing for --phase xe"),
               ("xe", ["--w-sl-floor", "0.5"], "--w-sl-floor means nothing for --phase xe"),
               ("xe", ["--progress", "true"], "--progress means nothing for --phase xe (it is for --phase rl or rpa)"),
               ("envmodel", ["--progress-weight", "2"], "--progress-weight means nothing for --phase envmodel"),
               ("envmodel", ["--val-last-k", "2"], "--val-last-k means nothing for --phase envmodel"),
               ("envmodel", ["--val-last-every", "2"], "--val-last-every means nothing for --phase envmodel")]


@pytest.mark.parametrize("phase, flags, says", MEANINGLESS, ids=["%s %s" % (m[0], m[1][0]) for m in MEANINGLESS])
def test_a_flag_meaningless_for_the_phase_is_refused(phase, flags, says, synth_dir, tmp_path, capsys):
    """`--phase rl --imagination zeros`, `--phase xe --env-language true` (the issue's; accepted and saved in the
    checkpoint's config), the budgets of the other phases (`--phase envmodel --iters 4`, `--phase xe --env-iters 4`:
    accepted, ignored and saved) and the like: one line, exit 2, no run folder. Planted bugs caught: the
    PHASE_FIELDS check removed (each trained, or went on to the --envmodel check); iters and env_iters out of
    PHASE_FIELDS (the budgets' cases trained); the language sizes for envmodel whatever its env_language."""
    out = tmp_path / "run"
    extra = ["--imagination", "untrained"] if phase == "rpa" else []
    one_line(rpa.main(["train", "--phase", phase, "--out", str(out), "--data-dir", synth_dir, *SMOKE, *extra,
                       *flags]), capsys, says)
    assert not out.exists()


ACCEPTED = [("xe", ["--iters", "4", "--val-last-k", "2", "--val-last-every", "1", "--lr", "0.01"]),
            ("envmodel", ["--env-iters", "4", "--env-language", "true", "--hidden", "8", "--word-emb", "8"]),
            ("rl", ["--iters", "4", "--progress", "true", "--progress-weight", "2", "--gamma", "0.5"]),
            ("rpa", ["--iters", "4", "--imagination", "untrained", "--progress", "true", "--val-last-k", "2"])]


@pytest.mark.parametrize("phase, flags", ACCEPTED, ids=[a[0] for a in ACCEPTED])
def test_a_flag_is_accepted_for_the_phases_it_means_something_for(phase, flags, synth_dir, tmp_path):
    """Each phase's own budget and the new fields where they mean something (progress: rl and rpa; val_last_k and
    val_last_every: xe, rl and rpa), the language sizes for an environment model that reads the instruction: accepted
    (check_train_args). Every field PHASE_FIELDS and NOT_IN_NUMPY name is a Config field, of the phases there are."""
    args = R.command_line(rpa.Config, "").parse_args(["train", "--phase", phase, "--out", str(tmp_path / "run"),
                                                       "--data-dir", synth_dir, *SMOKE, *flags])
    R.check_train_args(args, rpa.make_config("smoke", **R.config_overrides(args, rpa.Config)))
    assert set(R.PHASE_FIELDS) <= set(R.field_types(rpa.Config)) and set(R.NOT_IN_NUMPY) <= set(R.PHASE_FIELDS)
    assert all(set(p) <= set(R.PHASES) for p in R.PHASE_FIELDS.values())


def test_train_sh_passes_no_flag_meaningless_for_the_phase(fake, synth_dir, tmp_path, monkeypatch):
    """Every `rpa.py train` of train.sh, on the cpu preset with every ablation (RPA's budget CONT_ITERS, the rewards,
    the predictor) and on smoke, passes check_train_args' phase check (its checkpoints are the fake python's, so
    their config comparison is left out here). Planted bug caught: train.sh passing "${CONT[@]}" (--iters) to its
    envmodel stage."""
    monkeypatch.setattr(R, "check_same_config", lambda *a: None)
    monkeypatch.setenv("R2R_DATA", synth_dir)  # as train.sh gives it to rpa.py
    for preset in ("cpu", "smoke"):
        runs = tmp_path / preset
        env = {"RUNS": str(runs), "R2R_DATA": synth_dir, "PYTHON": fake[0], "FAKE_LOG": str(fake[1]), "PRESET": preset,
               "ABLATION": "1"}
        assert train_sh(env).returncode == 0
    made = [c for c in calls(fake[1]) if c[:2] == ["rpa.py", "train"]]
    assert {c[c.index("--phase") + 1] for c in made} == set(R.PHASES) and any("--iters" in c for c in made)
    for c in made:
        args = R.command_line(rpa.Config, "").parse_args(c[1:])
        args.out = str(tmp_path / "new")  # the flags are what is looked at here, not the stage folder after its export
        R.check_train_args(args, rpa.make_config(args.preset, **R.config_overrides(args, rpa.Config)))


def envmodel_checkpoint(path, cfg, vocab=("<pad>", "<unk>", "<eos>", "go"), feature_dim=16):
    """An environment model checkpoint of cfg at its initial weights, as phase 1 saves one."""
    model = rpa.EnvironmentModel(feature_dim, cfg, len(vocab))
    R.save_checkpoint(path, phase="envmodel", model=model.state_dict(), config=dataclasses.asdict(cfg), iteration=0,
                      vocab=list(vocab), feature_dim=feature_dim, notes={})


def test_a_checkpoint_is_accepted_by_its_config_not_its_shapes(synth_dir, tmp_path, capsys):
    """--phase rpa --env-residual true --envmodel M, M of the sigmoid form (the issue's: the shapes match, so it
    was accepted); M with env_language, for a run without; an --init of other features: one line naming each
    field with both values, exit 2, no run folder. The same config passes (check_train_args). Planted bugs caught:
    the --envmodel comparison removed (trained on, to the vocabulary's refusal); env_residual left out of
    ENVMODEL_FIELDS; the --init comparison removed."""
    sigmoid, language = str(tmp_path / "sigmoid.pt"), str(tmp_path / "language.pt")
    envmodel_checkpoint(sigmoid, rpa.make_config("smoke", env_residual=False))
    envmodel_checkpoint(language, rpa.make_config("smoke", env_language=True))
    base = ["train", "--phase", "rpa", "--data-dir", synth_dir, *SMOKE]
    out = tmp_path / "run"
    one_line(rpa.main([*base, "--out", str(out), "--env-residual", "true", "--envmodel", sigmoid]), capsys,
             "--envmodel %s was trained with env_residual false (here true): another computation" % sigmoid)
    one_line(rpa.main([*base, "--out", str(out), "--envmodel", language]), capsys,
             "was trained with env_language true (here false)")
    xe = rpa.make_config("smoke", features="none")
    model = rpa.Agent(4, 16, xe)
    init = str(tmp_path / "xe.pt")
    R.save_checkpoint(init, phase="xe", model=model.state_dict(), config=dataclasses.asdict(xe), iteration=4,
                      vocab=["<pad>", "<unk>", "<eos>", "go"], feature_dim=16, notes={})
    one_line(rpa.main([*base, "--out", str(out), "--imagination", "untrained", "--init", init]), capsys,
             '--init %s was trained with features "none" (here "geometry")' % init)
    assert not out.exists()
    args = R.command_line(rpa.Config, "").parse_args([*base, "--out", str(out), "--envmodel", sigmoid])
    R.check_train_args(args, rpa.make_config("smoke", data_dir=synth_dir))  # the same config: accepted


def resnet_file(path, synth_dir, value=1.0):
    """resnet:PATH, a file of 4-dimensional ResNet features (all value) for every viewpoint of the synthetic data,
    written whole into a new file (a new inode, as a copy or a download makes it)."""
    with open(os.path.join(synth_dir, "connectivity", "scans.txt")) as f:
        w = R.E.World(synth_dir, f.read().split(), "none")
    x = base64.b64encode(np.full((R.E.N_VIEWS, 4), value, np.float32).tobytes()).decode()
    path.parent.mkdir(exist_ok=True)
    (path.parent / "new").write_text("".join("\t".join([w.scans[w.scan_of[g]], vp, "640", "480", "60", x]) + "\n"
                                             for g, vp in enumerate(w.vp_ids)))
    os.replace(path.parent / "new", path)
    return "resnet:%s" % path


class Counted:
    """hashlib as support/runs.py sees it, counting the digests it makes."""
    made = 0

    @staticmethod
    def sha256():
        Counted.made += 1
        return hashlib.sha256()


def test_a_resnet_file_is_known_by_its_content_not_its_path(synth_dir, tmp_path, capsys, monkeypatch):
    """A run on resnet:A records A's sha256 in its checkpoints' notes (and its export's __meta__). Its --init with the
    same file at B (moved: the issue's, refused by path) is accepted, A's file read once for the check and the run;
    A with other bytes (the issue's, accepted by path) is refused naming both digests, and so is a --resume on it,
    every file as it was. A checkpoint of before (no digest) is compared by its path, as it was. Planted bugs
    caught: check_same_config comparing the path always (B refused); the digest recorded nowhere (A's other bytes
    accepted); the digest's cache removed (A read twice); Run's resume check removed (the resume went on)."""
    a, b = tmp_path / "A" / "feat.tsv", tmp_path / "B" / "feat.tsv"
    features = resnet_file(a, synth_dir)
    xe, sha = str(tmp_path / "xe"), hashlib.sha256(a.read_bytes()).hexdigest()
    resume = ["train", "--phase", "xe", "--out", xe, "--data-dir", synth_dir, *SMOKE, "--features", features]
    assert rpa.main(resume) == 0
    last = os.path.join(xe, "last.pt")
    for name in ("last.pt", "best.pt"):
        assert R.load_checkpoint(os.path.join(xe, name), rpa.Config)["notes"]["features_sha256"] == sha
    assert rpa.main(["export", last, str(tmp_path / "xe.npz")]) == 0
    assert R.E.read_npz(str(tmp_path / "xe.npz"), "an export")["__meta__"][()].count('"features_sha256": "%s"' % sha)

    shutil.copytree(a.parent, b.parent)
    rl = ["train", "--phase", "rl", "--data-dir", synth_dir, *SMOKE, "--init", last]
    monkeypatch.setattr(R, "hashlib", Counted)
    assert rpa.main([*rl, "--out", str(tmp_path / "rl"), "--features", "resnet:%s" % b]) == 0
    assert Counted.made == 1  # B's digest: made for the --init check, kept for the run's notes
    assert R.load_checkpoint(str(tmp_path / "rl" / "last.pt"), rpa.Config)["notes"]["features_sha256"] == sha

    resnet_file(a, synth_dir, value=2.0)  # A's path, other bytes
    other = hashlib.sha256(a.read_bytes()).hexdigest()
    one_line(rpa.main([*rl, "--out", str(tmp_path / "rl2"), "--features", features]), capsys,
             '--init %s was trained with features "%s" sha256 %s (here "%s" sha256 %s)'
             % (last, features, sha[:12], features, other[:12]))
    assert not (tmp_path / "rl2").exists()
    before = files(xe)
    one_line(rpa.main([*resume, "--resume"]), capsys, "--resume: %s was trained on other features: %s holds other "
             "bytes now (sha256 %s, then %s)" % (last, a, other[:12], sha[:12]))
    assert files(xe) == before

    old = torch.load(last, weights_only=True)
    del old["notes"]["features_sha256"]
    R.save_checkpoint(str(tmp_path / "old.pt"), **old)
    rl_old = [*rl[:-1], str(tmp_path / "old.pt"), "--out", str(tmp_path / "rl3")]
    one_line(rpa.main([*rl_old, "--features", "resnet:%s" % b]), capsys,
             'was trained with features "%s" (here "resnet:%s")' % (features, b))
    args = R.command_line(rpa.Config, "").parse_args([*rl_old, "--features", features])
    R.check_train_args(args, rpa.make_config("smoke", **R.config_overrides(args, rpa.Config)))  # its path: accepted


NOT_IMPLEMENTED = [("rl", dict(progress=True), None), ("rpa", dict(progress=True), None),
                   ("rpa", dict(progress=True, env_language=True),
                    "its environment model reads the instruction (env_language)"),
                   ("xe", dict(env_language=True), None)]


@pytest.mark.parametrize("phase, fields, says", NOT_IMPLEMENTED, ids=["rl progress", "rpa progress", "rpa both", "xe"])
def test_an_export_of_what_infer_numpy_does_not_implement_is_refused(phase, fields, says, tmp_path, capsys):
    """rpa.py export of an rpa checkpoint whose environment model reads the instruction (env_language, which
    infer_numpy.py does not implement), with a progress head beside it or not: one line naming it, exit 2, nothing
    written. A progress head alone (infer_numpy.py has it), and an xe checkpoint whose config says env_language
    (accepted before PHASE_FIELDS; it has no environment model): exported. Planted bugs caught: env_language left
    out of NOT_IN_NUMPY (the export written); progress left in it (the rl and rpa exports refused)."""
    cfg, vocab = rpa.make_config("smoke", **fields), ["<pad>", "<unk>", "<eos>", "go"]
    ckpt, out = str(tmp_path / "c.pt"), tmp_path / "c.npz"
    R.save_checkpoint(ckpt, phase=phase, model=rpa.Agent(len(vocab), 16, cfg, rpa=phase == "rpa").state_dict(),
                      config=dataclasses.asdict(cfg), iteration=0, vocab=vocab, feature_dim=16, notes={})
    if says is None:
        assert rpa.main(["export", ckpt, str(out)]) == 0 and out.exists()
        return
    one_line(rpa.main(["export", ckpt, str(out)]), capsys, "%s: %s, which infer_numpy.py does not implement"
             % (ckpt, says))
    assert not out.exists() and not list(tmp_path.glob(".tmp*"))


# ----------------------------------------------------------------------------------------------------------
# Ctrl-C while a command imports torch or numpy (seconds): one line and exit 130, as in main()


BLOCKED_IMPORT = """
import os, sys, time


class Blocked:
    # the first import named by $BLOCK_IMPORT waits here until the test's SIGINT, having said so in $BLOCK_READY
    def find_spec(self, name, path=None, target=None):
        if name == os.environ["BLOCK_IMPORT"] and not os.path.exists(os.environ["BLOCK_READY"]):
            open(os.environ["BLOCK_READY"], "w").close()
            while True:
                time.sleep(1)


sys.meta_path.insert(0, Blocked())
"""


COMMANDS = {"rpa.py": ["rpa.py", "eval", "none.pt"], "infer_numpy.py": ["infer_numpy.py", "none.npz"],
            **{m: ["-m", "support." + m, "--help"] for m in ("report", "imagine", "bench", "gpu_check", "r2r_tools")}}


@pytest.mark.parametrize("command, module", [("rpa.py", "numpy"), ("rpa.py", "torch"), ("infer_numpy.py", "numpy"),
                                             ("report", "numpy"), ("imagine", "torch"), ("bench", "torch"),
                                             ("gpu_check", "numpy"), ("r2r_tools", "numpy")])
def test_ctrl_c_while_a_command_imports_is_one_line_and_exit_130(command, module, tmp_path):
    """SIGINT to each command while it imports torch (the issue's: a traceback), or numpy, its first import: a
    sitecustomize holds the import until the signal has come, so the test waits on a file, never on a clock. One
    line, "error: interrupted ...", exit 130, nothing on stdout. Planted bugs caught: the hook of support/__init__.py
    not installed (the support commands and rpa.py: a traceback and SIGINT's own exit status); infer_numpy.py's guard
    around its imports removed (the same)."""
    (tmp_path / "sitecustomize.py").write_text(BLOCKED_IMPORT)
    ready = tmp_path / "ready"
    env = dict(os.environ, BLOCK_IMPORT=module, BLOCK_READY=str(ready),
               PYTHONPATH=os.pathsep.join(filter(None, [str(tmp_path), os.environ.get("PYTHONPATH")])))
    proc = subprocess.Popen([sys.executable, *COMMANDS[command]], cwd=ROOT, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # as Ctrl-C finds it
    try:
        until(lambda: ready.exists() or proc.poll() is not None, "%s reaching import %s" % (command, module))
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 130 and out == "" and err.startswith("error: interrupted") and err.count("\n") == 1, (
        proc.returncode, err[-2000:])


# ----------------------------------------------------------------------------------------------------------
# 5. Log rows bounded; a log that does not match its checkpoint is refused on resume


BAD_ROWS = [('{"iteration": true}', "its iteration is true, not a positive integer"),
            ('{"iteration": 0}', "its iteration is 0, not a positive integer"),
            ('{"iteration": "2"}', 'its iteration is "2", not a positive integer'),
            ('{"xe": 1.0}', "its iteration is null"),
            ('[2]', "not a JSON object"),
            ('{"iteration": 2, "xe": NaN}', "its xe is nan, not a finite number"),
            ('{"iteration": 2, "val": {"val_unseen": {"SR": Infinity}}}', "its val.val_unseen.SR is inf")]


@pytest.mark.parametrize("row, says", BAD_ROWS, ids=[r for r, _ in BAD_ROWS])
def test_a_log_row_out_of_bounds_is_refused_naming_its_line(row, says, tmp_path):
    """A row (not the last, or the last when it is JSON: a torn line is not) whose iteration is not a positive int
    ({"iteration": true} was a traceback downstream) or that holds a non-finite number: a DataError naming the file
    and line; a torn last line is still dropped. Planted bug caught: row_problem's iteration test back to
    isinstance(.., int) (true passed), its finite test removed (NaN passed)."""
    log = tmp_path / "log.jsonl"
    for lines in (['{"iteration": 1}', row, '{"iteration": 3}'], ['{"iteration": 1}', row]):
        log.write_text("\n".join(lines) + "\n")
        with pytest.raises(R.E.DataError, match="line 2, is not a row of the log") as err:
            R.read_log(str(log))
        assert says in str(err.value), err.value
    log.write_text('{"iteration": 1}\n{"iteration": 2, "xe": 1.')
    assert R.read_log(str(log)) == [{"iteration": 1}]


@pytest.fixture
def xe_run(synth_dir, tmp_path):
    """A finished xe run of 4 iterations (last.pt at 4, log rows 1 to 4) and the flags that resume it."""
    out = str(tmp_path / "xe")
    flags = ["train", "--phase", "xe", "--out", out, "--data-dir", synth_dir, *SMOKE]
    assert rpa.main(flags) == 0
    return out, flags + ["--resume"]


def edit_log(out, rows):
    with open(os.path.join(out, "log.jsonl"), "w") as f:
        f.write("".join(json.dumps(r) + "\n" for r in rows))


def files(out):
    return {n: open(os.path.join(out, n), "rb").read() for n in sorted(os.listdir(out)) if n != ".lock"}


def test_resume_refuses_a_log_that_does_not_match_its_checkpoint(xe_run, capsys):
    """--resume beside last.pt at iteration 4 with the log deleted, cut at 1 row, a row doubled, a gap (the issue's
    cases: the log then had gaps or duplicates): one line naming the problem, exit 2, every file as it was. Rows
    past last.pt are still dropped, and the resume passes. Planted bug caught: the log_problem check removed (each
    resumed, exit 0)."""
    out, resume = xe_run
    rows = R.read_log(os.path.join(out, "log.jsonl"))
    assert [r["iteration"] for r in rows] == [1, 2, 3, 4]
    for kept, says in ((None, "it is missing"), (rows[:1], "iteration 2 has no row"),
                       (rows[:2] + rows[1:], "iteration 2 has a second row"),
                       (rows[:1] + rows[2:], "iteration 2 has no row")):
        if kept is None:
            os.remove(os.path.join(out, "log.jsonl"))
        else:
            edit_log(out, kept)
        before = files(out)
        one_line(rpa.main(resume), capsys, "--resume: %s does not match %s (iteration 4): %s"
                 % (os.path.join(out, "log.jsonl"), os.path.join(out, "last.pt"), says))
        assert files(out) == before
    edit_log(out, rows + [{"iteration": 5, "xe": 1.0}])
    assert rpa.main(resume) == 0
    assert [r["iteration"] for r in R.read_log(os.path.join(out, "log.jsonl"))] == [1, 2, 3, 4]

"""The edges of a run (issue 40, items 3 to 5): a train.sh stage knows what it was made from (inputs.json: the
features' content, its flags, its checkpoints) and one made from other inputs stops train.sh before any work; a
checkpoint is accepted by config, not by shape (--envmodel, --init), a flag meaningless for the phase is refused,
an ablation that would copy a row is skipped; log rows are bounded, and a log that does not match its last.pt
is refused on resume. train.sh runs on test_train_sh's fake python; rpa.py in this process on the synthetic data."""
import dataclasses
import json
import os
import shutil

import pytest

import rpa
from support import runs as R
from test_train_sh import calls, fake, refused, snapshot, train_sh, trainings  # noqa: F401 (fake: a fixture)

SMOKE = ["--preset", "smoke", "--batch-size", "4", "--iters", "4", "--ckpt-every", "2", "--val-every", "2", "--quiet"]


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
    for name in ("rpa", "rpa_zeros", "rpa_untrained", "rl_cont"):  # made from the old rl: refused in turn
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
               ("rpa", ["--p-human", "0.5"], "--p-human means nothing for --phase rpa")]


@pytest.mark.parametrize("phase, flags, says", MEANINGLESS, ids=["%s %s" % (m[0], m[1][0]) for m in MEANINGLESS])
def test_a_flag_meaningless_for_the_phase_is_refused(phase, flags, says, synth_dir, tmp_path, capsys):
    """`--phase rl --imagination zeros`, `--phase xe --env-language true` (the issue's; accepted and saved in the
    checkpoint's config) and the like: one line, exit 2, no run folder. The budgets that scripts pass every phase
    (--iters, --env-iters) stay accepted. Planted bug caught: the PHASE_FIELDS check removed (each trained, or
    went on to the --envmodel check)."""
    out = tmp_path / "run"
    extra = ["--imagination", "untrained"] if phase == "rpa" else []
    one_line(rpa.main(["train", "--phase", phase, "--out", str(out), "--data-dir", synth_dir, *SMOKE, *extra,
                       *flags]), capsys, says)
    assert not out.exists()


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

"""README.md as a reader uses it: every command it shows runs as written, every link leads to a file and heading
that exist, its results table and verdict are the report's over the records, and it stays short; and the top level
is the design card (three Python files, one support folder, no import cycle).

The commands are the lines of its ```sh blocks and its inline code that starts with `python ` or ends in
`bash train.sh [test]`. A `python X.py ...` or `python -m support.x ...` must name a file or module that exists
and whose argument parser accepts the arguments as written (parsed by its own main(), stopped right after the
parse: nothing runs). A `bash train.sh` line runs for real, as written, with PYTHON=<the fake python of
test_train_sh.py> on the synthetic data, so train.sh's checks of its settings and its stages all run in moments.

Planted bugs caught: a misspelt flag in README (`--splt val_unseen`: "unrecognized arguments"); a setting
train.sh refuses (`SEED=2 ABLATION=all bash train.sh`: exit 2); a link to a heading that is not there
(`#deviation-16`); a cell of the results table changed (RPA's 37.8 -> 37.9, over five seeds; over eight, RPA's
val_unseen cell up 0.1); a number of the verdict (U 1.77 -> 1.78; over eight seeds, RPA minus tau' = 0's upper end
up 0.01) or the gate's range (0.48 -> 0.49) changed; a U of docs/results.md's five-seed table changed (1.77 -> 1.78),
or of its eight-seed table (RPA minus RL continued's U up 0.01); a U of the five-seed report's results.json changed
(1.77 -> 1.78: both its tests fail)."""
import argparse
import glob
import importlib
import importlib.util
import json
import os
import re
import shlex
import subprocess
import sys

import pytest

import conftest
import test_train_sh
from support import report

ROOT = conftest.ROOT
README = os.path.join(ROOT, "README.md")
MAX_BYTES = 9000  # the limit
FIRST_SCREEN = 60  # lines: what it is, the files, set-up and the three uses come before the results
STUDY = os.path.join(ROOT, "results", "study2", "cpu-geometry", "results.json")  # the report README's Results show
STUDY_COMMAND = "python -m support.report results/study2/cpu-geometry-s[0-7]"  # the command that wrote it
FIVE = os.path.join(ROOT, "results", "study2", "five-seeds", "results.json")  # the report after five seeds, which
# decided the three more (docs/results.md, "Five seeds"), kept as it was drawn
REPORTS = {STUDY: ("cpu-geometry-s[0-7]", 8), FIVE: ("cpu-geometry-s[0-4]", 5)}  # each report: its records' glob
INLINE = re.compile(r"`([^`\n]+)`")
TRAIN_SH = re.compile(r"^(\w+=\S+ )*bash train\.sh( test)?$")  # settings as shell words, then the script


def text():
    with open(README, encoding="utf-8") as f:
        return f.read()


def commands(md):
    """Every command README shows, as written: the lines of its sh blocks, then its inline ones, each once."""
    found = []
    for block in re.findall(r"^```sh\n(.*?)^```", md, flags=re.S | re.M):
        found += [line for line in block.splitlines() if line.strip()]
    found += [c for c in INLINE.findall(md) if c.startswith("python ") or TRAIN_SH.match(c)]
    return list(dict.fromkeys(found))


def bare(line):
    """The line without its comment and extra spaces."""
    return " ".join(shlex.split(line, comments=True))


def shell_words(line):
    """The words bash makes of the line in ROOT: split, and each glob expanded when it matches (else kept)."""
    words = []
    for w in shlex.split(line, comments=True):
        matches = sorted(glob.glob(w, root_dir=ROOT)) if any(c in w for c in "*?[") else []
        words += matches or [w]
    return words


class Parsed(Exception):
    """Raised by the patched parse_args once the parser has accepted the arguments."""


def parse_only(module, argv, monkeypatch):
    """Run module.main(argv) up to its parse_args and stop there: the Namespace, or the usage error's exit status."""
    parse = argparse.ArgumentParser.parse_args

    def parse_then_stop(self, args=None, namespace=None):
        raise Parsed(parse(self, args, namespace))

    with monkeypatch.context() as m:
        m.setattr(argparse.ArgumentParser, "parse_args", parse_then_stop)
        try:
            importlib.import_module(module).main(argv)
        except Parsed as done:
            return done.args[0]
        except SystemExit as exit:  # --help exits 0 once printed; a usage error exits 2 with one line
            return exit.code
    raise AssertionError("%s.main(%s) never parsed its arguments" % (module, argv))


def slug(heading):
    """GitHub's anchor of a markdown heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(path):
    with open(path, encoding="utf-8") as f:
        return {slug(h) for h in re.findall(r"^#+ (.+)$", f.read(), flags=re.M)}


# ----------------------------------------------------------------------------------------------------------


def test_readme_is_short_and_shows_before_it_tells():
    md = text()
    assert len(md.encode()) <= MAX_BYTES, len(md.encode())
    lines = md.splitlines()
    first = next(k for k, line in enumerate(lines, 1) if line.startswith("## "))
    assert first <= FIRST_SCREEN, first  # the first section heading (the results) comes after the first screen
    screen = "\n".join(lines[:first])
    for shown in ("| `rpa.py` |", "| `env_r2r.py` |", "| `infer_numpy.py` |", "| `train.sh` |", "bash train.sh test",
                  "PRESET=smoke bash train.sh", "| the paper | code |", "python infer_numpy.py rpa.npz"):
        assert shown in screen, shown
    for f in sorted(glob.glob(os.path.join(ROOT, "support", "*.py"))):  # each support file has its line
        if not f.endswith("__init__.py"):
            assert "| `support/%s` |" % os.path.basename(f) in md, f
    assert "ResNet-152" in md.split("## Results", 1)[1].split("\n## ", 1)[0]  # where results are shown
    for name in ("rpa.py", "env_r2r.py", "infer_numpy.py"):  # "what each of the three files is, in lines", true
        with open(os.path.join(ROOT, name)) as f:
            n = len(f.read().splitlines())
        assert "| `%s` | %d lines: " % (name, n) in screen, (name, n)


def test_python_commands_name_a_file_or_module_whose_parser_accepts_them(monkeypatch, capsys):
    checked = []
    for line in commands(text()):
        words = shell_words(line)
        if words[0] != "python":
            continue
        if words[1] == "-m":
            module, argv = words[2], words[3:]
            assert importlib.util.find_spec(module), "%s: no module %s" % (line, module)
        else:
            assert os.path.isfile(os.path.join(ROOT, words[1])), "%s: no file %s" % (line, words[1])
            module, argv = words[1][:-len(".py")], words[2:]
        capsys.readouterr()
        got = parse_only(module, argv, monkeypatch)
        err = capsys.readouterr().err
        assert isinstance(got, argparse.Namespace) or got == 0 and "--help" in argv, "%s: %s" % (line, err)
        checked.append(line)
    assert {STUDY_COMMAND, "python infer_numpy.py rpa.npz --split val_unseen",
            "python rpa.py export runs/cpu-geometry-s0/rpa/last.pt rpa.npz"} <= set(map(bare, checked)), checked


def test_train_sh_commands_run_as_written_on_the_fake_python(synth_dir, tmp_path):
    fake = tmp_path / "fake_python"
    fake.write_text(test_train_sh.FAKE.format(python=sys.executable))
    fake.chmod(0o755)
    base = {k: v for k, v in os.environ.items() if k not in test_train_sh.SETTINGS}
    lines = [c for c in commands(text()) if "bash train.sh" in c]
    assert {"bash train.sh test", "PRESET=smoke bash train.sh"} <= set(map(bare, lines)), lines
    for k, line in enumerate(lines):
        settings = dict(w.split("=", 1) for w in shlex.split(line, comments=True) if re.match(r"^\w+=", w))
        assert not {"RUNS", "R2R_DATA", "PYTHON"} & set(settings), line  # it must write under tmp_path only
        log = tmp_path / ("calls%d.jsonl" % k)
        env = dict(base, RUNS=str(tmp_path / ("runs%d" % k)), R2R_DATA=synth_dir, PYTHON=str(fake), FAKE_LOG=str(log))
        p = subprocess.run(["bash", "-c", line], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
        assert p.returncode == 0, "%s: %s" % (line, p.stderr[-2000:])
        calls = [json.loads(c) for c in open(log)]
        if bare(line).endswith(" test"):
            assert calls == [["pytest", "-q", "tests", *test_train_sh.XDIST]], calls
            continue
        trains = [c for c in calls if c[:2] == ["rpa.py", "train"]]
        option = lambda c, name: c[c.index(name) + 1]  # noqa: E731
        assert {option(c, "--preset") for c in trains} == {settings.get("PRESET", "cpu")}, line
        seeds = settings.get("SEEDS", settings.get("SEED", "0")).split()
        assert {option(c, "--seed") for c in trains} == set(seeds), line
        outs = {os.path.basename(option(c, "--out")) for c in trains}
        assert {"xe_sample", "rl", "envmodel", "rpa", "rpa_zeros", "rpa_untrained", "rl_cont"} <= outs, line
        assert ("rl_global" in outs) == (settings.get("ABLATION") in ("1", "rewards")), line
        assert any(c[0] == "support.report" for c in calls), line


def test_every_link_leads_to_a_file_and_heading():
    md = text()
    links = re.findall(r"\]\(([^)\s]+)\)", md)
    assert len(links) >= 20, links
    for link in links:
        if link.startswith(("http://", "https://")):
            continue
        path, _, anchor = link.partition("#")
        target = os.path.normpath(os.path.join(ROOT, path)) if path else README
        assert os.path.exists(target), link
        if anchor:
            assert target.endswith(".md") and anchor in anchors(target), link
    for image in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md):
        with open(os.path.join(ROOT, image), "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n", image


def check_table(md, res):
    """Each row of README's table: the report's last-4 mean ± sd over the seeds (Random, which has no validations: its
    one evaluation a seed), and the paper's cells, as the report formats them."""
    of, measure = len(res["seeds"]), report.MEASURES[1]
    rows = {r["row"]: r for r in res["table1"]}
    table = md.split("| model | val_unseen SR | val_seen SR |", 1)[1].split("\n\n", 1)[0].splitlines()[2:]
    assert len(table) >= 11, table
    f = lambda v: report.fmt(v, "SR")  # noqa: E731
    for line in table:
        label, *cells = [c.strip() for c in line.strip().strip("|").split("|")]
        row = rows[label]
        last_k = res["last_k"]["models"].get(row["name"])
        if last_k:
            want = [report.stat_md(last_k[s][measure], f, of) for s in ("val_unseen", "val_seen")]
        else:
            o = row["ours"]["measured"]
            want = [report.stat_md({"mean": o[s]["metrics"]["SR"], "std": o[s]["std"]["SR"], "n": o[s]["n"]["SR"]},
                                   f, of) for s in ("val_unseen", "val_seen")]
        paper = row["paper"]
        want.append("%s (%s)" % tuple(report.fmt(paper[s]["SR"], "SR") for s in ("val_unseen", "val_seen"))
                    if paper else "–")
        assert cells == want, (label, cells, want)


def check_verdict(md, res):
    """The verdict's numbers, in its order: RPA minus each of its three controls, then the progress look-ahead minus
    its two, each the paired mean [95 % interval] of the headline measure, with its U where no difference is shown
    and "RPA ahead" where the interval lies above 0; and the range of the gate's r over the seeds."""
    verdict = md.split("**Verdict**", 1)[1].split("\n\n", 1)[0].replace("\n", " ")
    key = "val_unseen SR, " + report.MEASURES[1]
    for block, controls in (("lookahead", ("rl_cont", "rpa_zeros", "rpa_untrained")),
                            ("progress", ("rpa_progress_zeros", "rl_cont_progress"))):
        for c in controls:
            x = res["comparisons"][block]["controls"][c][key]
            said = "%+.2f [%.2f, %.2f]" % (x["mean"], *x["ci"])
            said += {"no difference shown": " (U %.2f)" % x["U"], "RPA ahead": ": RPA ahead"}.get(x["verdict"], "")
            assert said in verdict, (c, said)
            verdict = verdict.split(said, 1)[1]  # in this order
    r = [p["r"] for p in res["gate"]["models"]["rpa_progress"]["per_seed"]]
    assert "r = %.2f-%.2f < %s" % (min(r), max(r), report.GATE) in md, r


def test_the_results_table_and_verdict_are_the_reports_over_the_records():
    """README's table and verdict: results/study2/cpu-geometry/results.json, the report over seeds 0-7's records."""
    md = text()
    assert STUDY_COMMAND in md
    with open(STUDY) as f:
        res = json.load(f)
    assert res["seeds"] == list(range(8)) and res["preset"] == "cpu" and res["features"] == "geometry"
    check_table(md, res)
    check_verdict(md, res)


@pytest.mark.parametrize("kept_path", list(REPORTS), ids=lambda p: os.path.basename(os.path.dirname(p)))
def test_the_studys_reports_are_what_report_py_makes_of_their_records(tmp_path, kept_path):
    """results/study2/cpu-geometry/results.json, which README and docs read, and five-seeds/, which docs read, are
    support/report.py's over their records today: every field but the command, the folder and the commit that wrote
    it, the records' folders read from the checkout's root (a record's metric changed by hand, or a report left
    behind a change to report.py, is caught; so was, in a clean clone, the absolute path of the checkout that wrote
    it)."""
    pattern, count = REPORTS[kept_path]
    records = sorted(glob.glob(os.path.join(ROOT, "results", "study2", pattern)))
    assert len(records) == count, records
    p = subprocess.run([sys.executable, "-m", "support.report", *records, "--out", str(tmp_path / "study")], cwd=ROOT,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    with open(tmp_path / "study" / "results.json") as f:
        made = json.load(f)
    with open(kept_path) as f:
        kept = json.load(f)
    for key in ("command", "commit"):
        made.pop(key), kept.pop(key)
    for res, folder in ((made, tmp_path / "study"), (kept, os.path.dirname(kept_path))):  # relative to the report
        res["run_dirs"] = [os.path.relpath(os.path.join(folder, d), ROOT) for d in res["run_dirs"]]
    assert made == kept


FIVE_SEEDS = {"RPA minus RL continued": ("lookahead", "rl_cont"), "RPA minus tau' = 0": ("lookahead", "rpa_zeros"),
              "RPA minus the untrained environment model": ("lookahead", "rpa_untrained"),
              "`rpa_progress` minus `rpa_progress_zeros`": ("progress", "rpa_progress_zeros"),
              "`rpa_progress` minus `rl_cont_progress`": ("progress", "rl_cont_progress"),
              "`rpa_progress` minus RPA (not a headline)": ("progress", "rpa")}


DOC_TABLES = {"### Five seeds": FIVE, "### Eight seeds": STUDY}  # docs/results.md's sections of the second study: the report each table is


@pytest.mark.parametrize("heading", list(DOC_TABLES))
def test_the_second_studys_tables_in_docs_are_the_reports(heading):
    """docs/results.md's "Five seeds" and "Eight seeds" tables: each difference's paired mean, sd, 95 % interval, U and
    verdict by both measures, as the five-seed and the eight-seed reports' results.json have them (a planted 1.77 ->
    1.78 is caught)."""
    with open(os.path.join(ROOT, "docs", "results.md"), encoding="utf-8") as f:
        doc = f.read().split(heading, 1)[1]
    with open(DOC_TABLES[heading]) as f:
        res = json.load(f)
    lines = ("| difference |" + doc.split("| difference |", 1)[1]).split("\n\n", 1)[0].splitlines()[2:]
    assert [line.split("|")[1].strip() for line in lines] == list(FIVE_SEEDS), lines
    for line in lines:
        label, *cells = [c.strip() for c in line.strip().strip("|").split("|")]
        block, control = FIVE_SEEDS[label]
        d = res["comparisons"][block]["controls"][control]
        k, last = d["val_unseen SR, " + report.MEASURES[1]], d["val_unseen SR"]
        want = ["%+.2f, %.2f" % (k["mean"], k["sd"]), "[%.2f, %.2f]" % tuple(k["ci"]), "%.2f" % k["U"], k["verdict"],
                "%+.2f, %.2f" % (last["mean"], last["sd"]), "[%.2f, %.2f]" % tuple(last["ci"])]
        assert cells == want, (label, cells, want)


# ----------------------------------------------------------------------------------------------------------
# The top level is the card: three Python files, one support folder, no import cycle, the NumPy path without torch

CARD = ["env_r2r.py", "infer_numpy.py", "rpa.py"]


def project_imports():
    """{module: the project's modules it imports, at its top or inside a function}, read from the source (ast)."""
    import ast
    files = {f[:-3]: os.path.join(ROOT, f) for f in CARD}
    files.update({"support." + f[:-3]: os.path.join(ROOT, "support", f)
                  for f in os.listdir(os.path.join(ROOT, "support")) if f.endswith(".py") and f != "__init__.py"})
    graph = {}
    for name, path in files.items():
        with open(path) as f:
            tree = ast.parse(f.read())
        found = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module:
                found |= {node.module} | {"%s.%s" % (node.module, a.name) for a in node.names}
        graph[name] = {m for m in found if m in files} | {m for m in found if m.split(".")[0] == "torch"}
    return graph


def test_the_top_level_is_the_card_and_no_module_imports_one_that_imports_it():
    """`ls *.py` gives the card's three files; everything else is in support/, each file opening with a one-line
    docstring; the project's import graph has no cycle; env_r2r.py and infer_numpy.py reach no torch and nothing of
    support/ or rpa.py. Planted bugs caught: a bench.py at the top; support/runs.py importing rpa (a cycle);
    infer_numpy.py importing support.runs (torch on the NumPy path)."""
    assert sorted(f for f in os.listdir(ROOT) if f.endswith(".py")) == CARD
    for f in sorted(os.listdir(os.path.join(ROOT, "support"))):
        if f.endswith(".py"):
            with open(os.path.join(ROOT, "support", f)) as fh:
                first = fh.readline()
            assert first.startswith('"""') and len(first.strip()) > 10, "support/%s opens without its line" % f
    graph = project_imports()
    modules = [m for m in graph if not m.startswith("torch")]

    def reach(m, seen=()):
        return set().union(*({n} | (reach(n, seen + (m,)) if n in graph and n not in seen else set())
                             for n in graph.get(m, ())))
    assert [m for m in modules if m in reach(m)] == [], "an import cycle"
    for light in ("env_r2r", "infer_numpy"):
        assert not {m for m in reach(light) if m.startswith(("torch", "support", "rpa"))}, light

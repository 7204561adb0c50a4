"""Plumbing shared by every command of the project, NumPy only (no torch, so that env_r2r.py and infer_numpy.py
stay light): the one-line error and exit codes, argument parsing, progress lines, files read with checks and
written atomically, the log reader and the side-by-side benchmark of two checkouts."""
import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
import zipfile

import numpy as np

MAX_JSON_BYTES = 256 << 20  # refused unread: the largest real file (R2R_train.json, results of train) is under 30 MB
MAX_MODEL_BYTES = 4 << 30  # checkpoints and exports: a resumable paper-preset last.pt is about 0.2 GB


class DataError(Exception):
    """A user's mistake (missing data, bad file, bad argument): the CLIs print it on one line, exit 2."""


def check_size(path, limit):
    """Refuse a file far larger than any real one before reading it whole."""
    size = os.path.getsize(path)
    if size > limit:
        raise DataError("%s is %.1f GB, far larger than any file of this kind (at most %.2f GB); refused unread"
                        % (path, size / 1e9, limit / 1e9))


def read_json(path):
    """A JSON file's content; a file that is too large, unreadable or not JSON is a DataError naming it."""
    try:
        check_size(path, MAX_JSON_BYTES)
        with open(path) as f:
            return json.load(f)
    except OSError as e:
        raise DataError("cannot read %s: %s" % (path, e.strerror or e)) from None
    except ValueError as e:
        raise DataError("%s is not valid JSON: %s" % (path, e)) from None
    except RecursionError:
        raise DataError("%s is nested too deeply to be a file of this project; refused" % path) from None


NPY_HEADERS = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}


def read_npz(path, what):
    """The arrays of an .npz file, read without pickles and only once every .npy header claims no more than the
    zip holds (no array is allocated that the file does not hold); anything else is `path: not <what> (why)`."""
    if not os.path.isfile(path):
        raise DataError("%s: no such file" % path)
    check_size(path, MAX_MODEL_BYTES)
    try:
        with zipfile.ZipFile(path) as z:
            claimed = sum(i.file_size for i in z.infolist())
            if claimed > MAX_MODEL_BYTES:
                raise DataError("%s claims %.1f GB of arrays, more than any file of this kind" % (path, claimed / 1e9))
            for info in z.infolist():
                with z.open(info) as fh:
                    shape, _, dtype = NPY_HEADERS[np.lib.format.read_magic(fh)](fh)
                if math.prod(shape) * dtype.itemsize > info.file_size:
                    raise DataError("%s: %s claims shape %s, more than the file holds; refused"
                                    % (path, info.filename, shape))
        with np.load(path, allow_pickle=False) as f:
            return {k: f[k] for k in f.files}
    except (KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise DataError("%s: not %s (%s)" % (path, what, str(err).splitlines()[0][:150])) from None


def is_number(x):
    """A finite JSON number (not a boolean)."""
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def is_list_of(x, kind):
    return isinstance(x, list) and all(isinstance(v, kind) for v in x)


TMP_PREFIX = ".tmp-"  # atomic_save's temp files: one left by a killed write is never a file of the user's


def atomic_save(path, write):
    """Write a file through a temp file in the same folder, fsync and rename: never a half file. The file gets
    the permissions of any new file (0666 less the umask; a temp file alone would be 0600); a write that
    fails is a DataError naming the file."""
    folder = os.path.dirname(os.path.abspath(path))
    tmp = None
    try:
        os.makedirs(folder, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=folder, prefix=TMP_PREFIX)
        umask = os.umask(0)  # read the umask: setting it is the only way
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        if tmp and os.path.exists(tmp):
            os.unlink(tmp)
        if isinstance(err, OSError):
            raise DataError("cannot write %s: %s" % (path, err.strerror or err)) from None
        raise


def check_output(path, inputs=()):
    """Refuse, before any work, an output path that cannot be written (a directory, under a file, a read-only
    place) or that is, or lies inside, anything the command reads: each of `inputs` is a file or a folder (its
    checkpoints or export, the data folder, the feature cache, a ResNet file; see env_r2r.inputs_of). Both sides are
    compared as resolved real paths, so that neither a symlink nor `..` gets around the rule, and an existing
    output that is the same file as an input (a hard link) counts too. No path (None, ""): nothing to check."""
    if not path:
        return
    real = os.path.realpath(path)
    for inp in (i for i in inputs if i):
        where = os.path.realpath(inp)
        if real == where or (os.path.exists(path) and os.path.exists(inp) and os.path.samefile(path, inp)):
            raise DataError("%s is an input of this command; refusing to overwrite it (choose another output)" % path)
        if real.startswith(where.rstrip(os.sep) + os.sep):
            raise DataError("%s lies in %s, which this command reads; refusing to write there (choose an output "
                            "outside it)" % (path, inp))
    if os.path.isdir(path):
        raise DataError("cannot write %s: it is a directory" % path)
    folder = os.path.dirname(os.path.abspath(path))
    while not os.path.exists(folder):  # the nearest folder that exists: the rest will be created in it
        folder = os.path.dirname(folder)
    if not os.path.isdir(folder):
        raise DataError("cannot write %s: %s is a file" % (path, folder))
    try:  # a nameless file, gone when closed: the only test of writing that holds for root too
        tempfile.TemporaryFile(dir=folder).close()
    except OSError as err:
        raise DataError("cannot write %s: %s" % (path, err.strerror or err)) from None


def write_json(path, obj):
    atomic_save(path, lambda f: f.write(json.dumps(obj).encode()))


def bench_against(script, flags, against, rounds):
    """`python TREE/script flags` of this checkout and of the checkout `against` (an older commit, say), alternating
    for `rounds` rounds in subprocesses with the same flags and threads, so that a slow spell of a shared machine
    hits both. Each run's last line is a JSON object of figures. Prints and returns {figure: {"against", "this",
    "ratio"}}: the medians over the rounds of every number both print, and this / against."""
    trees = {"this": os.path.dirname(os.path.abspath(__file__)), "against": os.path.abspath(against)}
    if not os.path.isfile(os.path.join(trees["against"], script)):
        raise DataError("--against %s: no %s there" % (against, script))
    runs = {name: [] for name in trees}
    for r in range(rounds):
        for name, tree in trees.items():
            progress("\r[bench] round %d/%d: %s   " % (r + 1, rounds, tree))
            path = os.path.join(tree, script)
            p = subprocess.run([sys.executable, path, *flags], capture_output=True, text=True)
            try:
                if p.returncode:
                    raise ValueError("exit %d" % p.returncode)
                runs[name].append(dict(json.loads(p.stdout.strip().splitlines()[-1])))
            except (IndexError, ValueError, TypeError):
                why = (p.stderr.strip().splitlines() or ["no figures printed"])[-1]
                raise DataError("--against: %s %s failed: %s" % (path, " ".join(flags), why)) from None
    progress("\n")
    print("%d round(s), medians: this checkout (%s) against %s" % (rounds, trees["this"], trees["against"]))
    print("| figure | against | this | this / against |\n|---|---:|---:|---:|")
    res = {}
    for key in (k for k, v in runs["this"][0].items() if is_number(v) and is_number(runs["against"][0].get(k))):
        old, new = (float(np.median([run[key] for run in runs[name]])) for name in ("against", "this"))
        res[key] = {"against": old, "this": new, "ratio": new / old if old else float("nan")}
        print("| %s | %.3f | %.3f | %.2fx |" % (key, old, new, res[key]["ratio"]))
    return res


class ArgParser(argparse.ArgumentParser):
    """argparse, but a usage mistake is one line and exit 2, as every other mistake (rpa.py and infer_numpy.py too)."""

    def error(self, message):
        print("error: %s (see --help)" % message, file=sys.stderr)
        sys.exit(2)


def bounded(kind, lo, hi=None):
    """An argparse type: a finite int or float from lo to hi (inclusive); else a usage error (one line, exit 2)."""
    def parse(s):
        try:
            x = kind(s)
        except ValueError:
            raise argparse.ArgumentTypeError("%r is not a%s number" % (s, "n integer" if kind is int else "")) from None
        if not (math.isfinite(x) and x >= lo and (hi is None or x <= hi)):
            raise argparse.ArgumentTypeError("%s is out of range (%s)" % (
                s, "%s to %s" % (lo, hi) if hi is not None else "at least %s" % lo))
        return x
    return parse


PLAIN_EVERY_S = 30.0  # off a terminal, one plain progress line at most this often (as tqdm's mininterval)
_progress = {"open": False, "last": -PLAIN_EVERY_S}  # a line on a terminal waits for its newline; last plain line


def progress(msg):
    """A progress message on stderr. On a terminal it is written as it is: a progress line starts with \\r and
    rewrites itself, and the last message ends with a newline. Off a terminal (a file, a pipe, nohup) each
    \\r line becomes a plain line, at most one per PLAIN_EVERY_S seconds, so that a log stays readable.
    Remembers whether a terminal line is left open, so that an error starts on a line of its own."""
    if not msg:
        return
    if not sys.stderr.isatty():
        now = time.monotonic()
        line = msg.strip("\r\n").rstrip()
        rewrites = msg.startswith("\r") and not msg.endswith("\n")
        if not line or (rewrites and now - _progress["last"] < PLAIN_EVERY_S):
            return
        if rewrites:
            _progress["last"] = now
        print(line, file=sys.stderr, flush=True)
        return
    print(msg, end="", file=sys.stderr, flush=True)
    _progress["open"] = not msg.endswith("\n")


def cli_exit(err):
    """How every CLI stops on err: one line on stderr and an exit code. A user's mistake (DataError) exits 2,
    Ctrl-C 130; output piped into a reader that has gone (| head) ends quietly with 141, as on SIGPIPE."""
    if isinstance(err, BrokenPipeError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        for fd in (1, 2):  # Python flushes both at exit: a closed pipe must not raise again there
            os.dup2(devnull, fd)
        return 141
    if _progress["open"]:
        progress("\n")
    if isinstance(err, KeyboardInterrupt):
        print("error: interrupted; every file written so far is complete (a training continues with --resume)",
              file=sys.stderr)
        return 130
    print("error: %s" % err, file=sys.stderr)
    return 2


def read_log(path, upto=None):
    """The rows of a run's log.jsonl, each a dict with an integer "iteration" ([] when there is no file), those
    past iteration `upto` left out when it is given. A torn last line (a run killed while writing it, so past
    its last checkpoint) is dropped; any other line that is not a row is a DataError naming it."""
    if not os.path.isfile(path):
        return []
    check_size(path, MAX_JSON_BYTES)
    with open(path, errors="replace") as f:
        lines = [x for x in f.read().splitlines() if x.strip()]
    rows = []
    for k, line in enumerate(lines):
        try:
            row = json.loads(line)
        except (ValueError, RecursionError):
            row = None
        if not (isinstance(row, dict) and isinstance(row.get("iteration"), int)):
            if k == len(lines) - 1:
                break
            raise DataError("%s, line %d, is not a row of the log; repair or remove it" % (path, k + 1))
        if upto is None or row["iteration"] <= upto:
            rows.append(row)
    return rows

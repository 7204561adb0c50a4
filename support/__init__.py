"""Support code of the RPA reference, apart from the method (rpa.py, env_r2r.py, infer_numpy.py): run folders and
checkpoints (runs), the report and records (report), the look-ahead analysis (imagine), the benchmarks (bench) and
the simulator's command line (r2r_tools). Run each from the project's root: python -m support.report RUN.

Importing the package makes a Ctrl-C that comes before a command's main() catches it (while torch imports, seconds)
main()'s one line and exit 130 (env_r2r.cli_exit); rpa.py imports it first for that."""
import os
import sys


def _interrupted(kind, value, traceback, _hook=sys.excepthook):
    """sys.excepthook: a KeyboardInterrupt that reached the top is one line and exit 130; all else as before."""
    if not issubclass(kind, KeyboardInterrupt) or hasattr(sys, "ps1"):  # the interactive prompt keeps its own
        return _hook(kind, value, traceback)
    import env_r2r
    code = env_r2r.cli_exit(value)
    sys.stderr.flush()
    os._exit(code)  # a hook cannot raise SystemExit; nothing is open yet before main()


sys.excepthook = _interrupted

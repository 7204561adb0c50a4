"""Support code of the RPA reference, apart from the method (rpa.py, env_r2r.py, infer_numpy.py): run folders and
checkpoints (runs), the report and records (report), the look-ahead analysis (imagine), the benchmarks (bench) and
the simulator's command line (r2r_tools). Run each from the project's root: python -m support.report RUN."""

#!/usr/bin/env bash
# RPA (Wang et al., ECCV 2018) on R2R, end to end.
#   bash train.sh          set up, then run the whole pipeline for $PRESET (default cpu), per seed
#   bash train.sh test     set up, then run the test suite
# Settings (environment): PRESET=paper|cpu|smoke  FEATURES=geometry|view|none|resnet:PATH  SEEDS="0 1 2" (or SEED=0)
#                         DEVICE=auto|cpu|cuda  R2R_DATA=path/to/r2r  RUNS=runs
#                         ABLATION="rewards predictor" (Table 2's rewards; RPA with the paper's action predictor,
#                                  skipped on a preset whose RPA has it: smoke, paper), 1: both
#                         EVAL_LIMIT=N: evaluate the first N instructions of each split (0: all; smoke: 200)
#                         CONT_ITERS=N: iterations of RPA, its two controls and "RL, continued" (0: the preset's; cpu: 1000)
#                         JOBS=N: with several seeds, how many train side by side, one torch thread each (default 2);
#                                 with one seed and JOBS >= 2, its stages run in two lanes, one thread each
# Every setting is checked before any work: a mistake (a bad value, one set but empty, SEED and SEEDS that differ,
# an argument other than `test`) is one line "error: ..." on stderr and exit 2.
# RUNS belongs to one invocation at a time (a lock on $RUNS/.train.sh.lock, held until its last stage ends): a second
# one on the same RUNS is refused before it writes anything. Ctrl-C ends every stage, leaves no .tmp of train.sh's
# and says one line; the next invocation resumes there.
# Per seed: the baselines; XE; model-free RL from it; the environment model; RPA from model-free RL; two controls
# of RPA from the same start for as many iterations (rpa_zeros: the imagined trajectories tau' replaced by zeros;
# rpa_untrained: the environment model at its initial weights); "model-free RL, continued" from the same start;
# teacher forcing; beyond the paper, the look-ahead that sees progress (rpa_progress) and its two controls
# (rpa_progress_zeros, rl_cont_progress); the oracles of RPA and rpa_progress (imagine_*/); evaluation; NumPy
# inference of RPA (best and last checkpoints); the report. Each seed runs into
# $RUNS/<preset>-<features>-s<seed>; with several seeds the report over them goes to $RUNS/<preset>-<features>.
# A failing stage stops train.sh with its exit status and leaves no .tmp file. Started again with the same
# settings, train.sh skips every finished stage and resumes a killed one from its last checkpoint. A training stage
# records what it was made from (its inputs.json); one, done or killed, whose inputs differ now (another ResNet file's
# content, a changed start checkpoint) stops train.sh before any work: one line, exit 2.
set -euo pipefail
set -f  # no file name expansion: SEEDS and ABLATION are split into words, never matched against files
cd "$(dirname "$0")"

# --- settings, checked before any work --------------------------------------------------------------------
die() { echo "error: $*" >&2; exit 2; }
integer() { [[ "$1" =~ ^[0-9]{1,10}$ ]] && (( 10#$1 <= $2 )); }  # integer VALUE MAX: a decimal from 0 to MAX
[ $# = 0 ] || [ "$1" = test ] ||
  die "$1: train.sh takes no argument but test; settings are environment variables (PRESET=smoke bash train.sh)"
# A setting set to nothing (or blanks) is a mistake, not a request for the default: the user meant some value.
for name in PRESET FEATURES SEED SEEDS DEVICE ABLATION RUNS EVAL_LIMIT CONT_ITERS JOBS PYTHON R2R_DATA; do
  if [ -n "${!name+set}" ] && [ -z "${!name//[[:space:]]/}" ]; then
    die "$name is empty: give it a value, or unset it for its default"
  fi
done
if [ -n "${SEED+set}" ] && [ -n "${SEEDS+set}" ]; then  # which one would win is a guess: refuse unless they agree
  one=($SEED) all=($SEEDS)
  [ "${one[*]}" = "${all[*]}" ] || die "SEED=$SEED and SEEDS=$SEEDS differ: set one of them"
fi
PRESET=${PRESET:-cpu}; FEATURES=${FEATURES:-geometry}; DEVICE=${DEVICE:-auto}; ABLATION=${ABLATION:-0}
if [ -n "${SEEDS+set}" ]; then SEEDS_NAME=SEEDS; else SEEDS_NAME=SEED; fi
SEEDS=${SEEDS-${SEED:-0}}; RUNS=${RUNS:-runs}
# Evaluation on the first EVAL_LIMIT instructions of each split (0: all); the smoke preset only checks the plumbing.
EVAL_LIMIT=${EVAL_LIMIT:-$([ "$PRESET" = smoke ] && echo 200 || echo 0)}
# RPA, its two controls and "model-free RL, continued" train this many iterations from the model-free RL model
# (0: the preset's).
CONT_ITERS=${CONT_ITERS:-$([ "$PRESET" = cpu ] && echo 1000 || echo 0)}

case "$PRESET" in paper|cpu|smoke) ;; *) die "PRESET=$PRESET: choose paper, cpu or smoke";; esac
case "$FEATURES" in
  geometry|view|none) FTAG=$FEATURES;;
  resnet:?*) tsv=${FEATURES#resnet:}
    [ -f "$tsv" ] && [ -r "$tsv" ] || die "FEATURES=$FEATURES: $tsv is not a readable file"
    FTAG=resnet-$(basename "$tsv" | sed 's/\.[^.]*$//; s/[^A-Za-z0-9_-]/_/g');;
  *) die "FEATURES=$FEATURES: choose geometry, view, none or resnet:PATH";;
esac
case "$DEVICE" in auto|cpu|cuda) ;; *) die "DEVICE=$DEVICE: choose auto, cpu or cuda";; esac
for a in $ABLATION; do
  case "$a" in 0|1|rewards|predictor) ;; *) die "ABLATION=$ABLATION: choose from 0, 1, rewards, predictor";; esac
done
seeds=()
for s in $SEEDS; do
  integer "$s" 999999999 || die "$SEEDS_NAME=$SEEDS: seed $s is not an integer from 0 to 999999999"
  [[ " ${seeds[*]} " != *" $((10#$s)) "* ]] || die "$SEEDS_NAME=$SEEDS: seed $((10#$s)) is named twice"
  seeds+=("$((10#$s))")
done
integer "$EVAL_LIMIT" 10000000 || die "EVAL_LIMIT=$EVAL_LIMIT: choose an integer from 0 to 10000000 (0: every instruction)"
integer "$CONT_ITERS" 10000000 || die "CONT_ITERS=$CONT_ITERS: choose an integer from 0 to 10000000 (0: the preset's)"
JOBS=${JOBS:-2}
integer "$JOBS" 16 && [ "$((10#$JOBS))" -ge 1 ] || die "JOBS=$JOBS: choose how many seeds train side by side, 1 to 16"
JOBS=$((10#$JOBS))
EVAL_LIMIT=$((10#$EVAL_LIMIT)); CONT_ITERS=$((10#$CONT_ITERS))
if [ -n "${R2R_DATA:-}" ]; then
  scans=$R2R_DATA/connectivity/scans.txt
  [ -f "$scans" ] && [ -r "$scans" ] || die "R2R_DATA=$R2R_DATA: not a folder holding connectivity/scans.txt (unset it to download the data)"
fi
# RUNS reaches mkdir, find and the report as an argument: a leading - would be read as an option.
case "$RUNS" in -*) die "RUNS=$RUNS starts with -, which a command would read as an option: write ./$RUNS";; esac
runs_at=$(realpath -m -- "$RUNS"); data_at=$(realpath -m -- "${R2R_DATA:-data/r2r}")
case "$runs_at/" in "$data_at"/*) die "RUNS=$RUNS lies in the R2R data folder $data_at: choose a folder outside it";; esac
up=$runs_at; while [ ! -e "$up" ]; do up=$(dirname "$up"); done  # the nearest part that exists: the rest goes in it
# Tried, not read from the permission bits: root passes -w almost everywhere, and /proc refuses even root.
probe=$(mktemp -p "$up" .train.sh-probe.XXXXXX 2>/dev/null) && rm -f -- "$probe" ||
  die "RUNS=$RUNS: $up is not a folder this user can write"
CONT=(); [ "$CONT_ITERS" = 0 ] || CONT=(--iters "$CONT_ITERS")
PY=${PYTHON:-python3}
"$PY" -c "" > /dev/null 2>&1 || die "${PYTHON+PYTHON=}$PY: not a Python this user can run (set PYTHON to one)"

# --- set-up: use the current Python when it has everything, else a .venv -----------------------------
if ! "$PY" -c "import numpy, scipy, torch, pytest, hypothesis, matplotlib" 2>/dev/null; then
  if [ ! -x .venv/bin/python ]; then
    echo "setting up .venv (torch 2.13.0 CPU build first, then requirements.txt)" >&2
    "$PY" -m venv .venv
  fi
  PY=.venv/bin/python
  if ! "$PY" -c "import numpy, scipy, torch, pytest, hypothesis, matplotlib" 2>/dev/null; then
    "$PY" -m pip install -q --upgrade pip
    "$PY" -m pip install -q torch==2.13.0
    "$PY" -m pip install -q -r requirements.txt
  fi
fi
# DEVICE=cuda needs the torch just set up: checked here, before the data and any stage.
if [ "$DEVICE" = cuda ] && ! "$PY" -c "import sys, torch; sys.exit(not torch.cuda.is_available())" 2>/dev/null; then
  die "DEVICE=cuda: torch sees no CUDA device here; choose DEVICE=auto or cpu"
fi

# --- data ------------------------------------------------------------------------------------------------
if [ -z "${R2R_DATA:-}" ]; then  # (a failed download stops train.sh: not `download && export`, which set -e ignores)
  [ -f data/r2r/connectivity/scans.txt ] || "$PY" -m support.r2r_tools download --dest data/r2r
  export R2R_DATA=data/r2r
fi

if [ "${1:-}" = "test" ]; then
  shift
  par=()
  if "$PY" -c "import xdist" 2>/dev/null; then  # two processes, a test file at a time, one thread each (2 x 2 spin)
    par=(-n 2 --dist loadfile); export OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}"
  fi
  exec "$PY" -m pytest -q tests "${par[@]}" "$@"
fi

# --- RUNS is this invocation's: locked before anything in it is touched --------------------------------------
# The lock is on fd 9, which every lane, seed and stage inherits, so it holds until the last of them ends, even
# one left running by a kill of train.sh. The file stays: removing it would let a third invocation lock a file
# that is no longer the one a second opens. A refused invocation only opens it (>>: no write, no new time).
mkdir -p -- "$RUNS"
lock=$RUNS/.train.sh.lock
exec 9>> "$lock"
flock -n 9 ||
  die "RUNS=$RUNS is in use by another train.sh (process $(cat -- "$lock")): wait for it to end, or choose another RUNS"
echo $$ > "$lock"

# Ctrl-C reaches every process of train.sh (the terminal signals the whole process group): each python ends with
# its own line and its files whole; then train.sh removes the stage outputs it had open (*.json.tmp, written only
# by stage) and says one line. Each lane and seed runs in a subshell that exits at once on Ctrl-C (`lane`), so that
# none goes on to its next stage or says its stage "failed".
interrupted() {
  trap '' INT  # a second Ctrl-C does not cut the clean-up short
  wait  # the lanes and seeds, ending with their pythons
  local seed
  for seed in "${seeds[@]}"; do
    [ ! -d "$RUNS/$PRESET-$FTAG-s$seed" ] ||
      find "$RUNS/$PRESET-$FTAG-s$seed" -maxdepth 2 -type f -name '*.json.tmp' -delete
  done
  echo "error: interrupted; train.sh goes on from here when started again with the same settings" >&2
  exit 130
}
trap interrupted INT
lane() { trap 'exit 130' INT; "$@"; }  # lane F ARGS...: F in a subshell of its own (as `( lane F ) &`)

say() { echo "[$(date +%H:%M:%S)]${RUN:+ ${RUN##*/}:} $*" >&2; }

# What a training stage is made from: the features by their content (a ResNet file by its sha256, once per
# invocation: the run folder is named by the file's base name, which another file may share), its flags, its
# --init and --envmodel checkpoints by their sha256.
sha256() { if [ -f "$1" ]; then echo "sha256:$(sha256sum < "$1" | cut -c1-64)"; else echo missing; fi; }
FEATURES_ID=$FEATURES
if [ -n "${tsv:-}" ]; then FEATURES_ID="resnet $(sha256 "$tsv")"; fi

# made_from ARGS...: what the stage that trains with `rpa.py train "${COMMON[@]}" ARGS...` is made from, as the JSON
# of its inputs.json, one flag a line: each flag and value, but --device (where it runs, not what), the features and
# the checkpoints as above. (Every value is a word of train.sh's: nothing to escape.)
made_from() {
  local sep='{' flag value
  set -- "${COMMON[@]}" "$@"
  while [ $# -gt 0 ]; do
    flag=$1 value=$2; shift 2
    case $flag in
      --device) continue;;
      --features) value=$FEATURES_ID;;
      --init|--envmodel) value=$(sha256 "$value");;
    esac
    printf '%s"%s": "%s"\n' "$sep" "$flag" "$value"; sep=,
  done
  echo '}'
}

# check_inputs NAME ARGS...: the stage NAME of $RUN, when done or resumable (last.pt), was made from what train
# NAME ARGS... would make it from now; else one line naming the flags that differ, exit 2. A stage done before
# train.sh recorded inputs (no inputs.json) passes: what it was made from is unknown, and removing a finished
# training on a guess would lose a user's work (its line says it is unchecked).
check_inputs() {
  local dir=$RUN/$1 was now changed; shift
  [ -f "$dir/inputs.json" ] && { [ -f "$dir/done.json" ] || [ -f "$dir/last.pt" ]; } || return 0
  was=$(cat -- "$dir/inputs.json"); now=$(made_from "$@")
  [ "$was" != "$now" ] || return 0
  changed=$(printf '%s\n%s\n' "$was" "$now" | sort | uniq -u | sed -n 's/^[{,]"\([^"]*\)".*/\1/p' | sort -u |
            paste -sd ' ' -)
  die "$dir was made from other inputs (${changed:-its inputs.json}): remove the stage folder to retrain it"
}

# stage OUT CMD...: one step that writes the file OUT from the standard output of CMD; skipped when OUT exists.
# CMD writes OUT.tmp, renamed to OUT once CMD has succeeded; a failing CMD stops train.sh with its exit status,
# OUT.tmp removed. (Not `[ -f OUT ] || { CMD > OUT.tmp && mv ...; }`: set -e is off inside such a list.)
stage() {
  local out=$1 rc=0; shift
  [ -f "$out" ] && return
  "$@" > "$out.tmp" || rc=$?
  if [ $rc != 0 ]; then rm -f -- "$out.tmp"; say "stopped: ${out#"$RUN/"} failed with exit status $rc"; exit $rc; fi
  mv -- "$out.tmp" "$out"
}

last_line() { "$@" | tail -n 1; }  # last_line CMD...: the last line of CMD's output (its metrics); CMD's status

# train NAME ARGS...: one phase into $RUN/NAME, a stage whose file is NAME/done.json; resumes a killed run.
# With CHECKING set, it only checks the stage's inputs (check_inputs). Before it trains, it writes DIR/inputs.json.
train() {
  local name=$1; shift
  if [ -n "${CHECKING:-}" ]; then check_inputs "$name" "$@"; return; fi
  if [ -f "$RUN/$name/done.json" ]; then
    say "$name: done$([ -f "$RUN/$name/inputs.json" ] || echo " before train.sh recorded inputs (unchecked)"), skipped"
    return
  fi
  say "$name: training ($*)"
  mkdir -p "$RUN/$name"
  made_from "$@" > "$RUN/$name/inputs.json.tmp"
  mv -- "$RUN/$name/inputs.json.tmp" "$RUN/$name/inputs.json"
  stage "$RUN/$name/done.json" run_phase "$RUN/$name" "$@"
}

# run_phase DIR ARGS...: `rpa.py train` into DIR, with --resume when DIR/last.pt exists (a killed run); prints
# done.json: the seconds it took, summed over the runs that resumed it, and its last log row.
run_phase() {
  local dir=$1; shift
  local resume=() t0 final prev=0 since
  [ ! -f "$dir/wall_s" ] || prev=$(cat "$dir/wall_s")
  # A stage killed after a checkpoint resumes, and the killed run's time up to that checkpoint counts (from its
  # start, in DIR/started, to last.pt's time; what came after it is trained again). One killed before its first
  # checkpoint starts afresh, its partial files removed, unless a run holds the folder's lock (then rpa.py
  # refuses it, naming that run).
  if [ -f "$dir/last.pt" ]; then resume=(--resume)
    if [ -f "$dir/started" ]; then
      since=$(( $(stat -c %Y "$dir/last.pt") - $(cat "$dir/started") ))  # <= 0: killed before a new checkpoint
      (( since <= 0 )) || prev=$(( prev + since ))
    fi
  else flock -n "$dir/.lock" rm -f -- "$dir/log.jsonl" "$dir/best.pt" || true; fi
  t0=$(date +%s)
  echo "$prev" > "$dir/wall_s" && echo "$t0" > "$dir/started" || return
  final=$("$PY" rpa.py train "${COMMON[@]}" --out "$dir" "${resume[@]}" "$@" | tail -n 1) || return
  echo $(( prev + $(date +%s) - t0 )) > "$dir/wall_s" && rm -f -- "$dir/started" || return
  "$PY" -c 'import json, sys; print(json.dumps({"seconds": int(sys.argv[1]), "final": json.loads(sys.argv[2])}))' \
    "$(cat "$dir/wall_s")" "$final"
}

# evaluate NAME...: greedy val_seen / val_unseen metrics of each run's best and last checkpoints, in one
# process; then the last checkpoints again with the instructions shuffled across episodes. rpa.py eval writes
# each metrics file through a temporary file itself; its logs are appended to, a later invocation's (an ablation
# on a finished seed) after the first's. With LANES=2 the shuffled evaluation runs beside the other.
evaluate() {
  local todo=() shuf=() name which
  for name in "$@"; do
    for which in best last; do
      [ -f "$RUN/eval/${name}_${which}_val_unseen.metrics.json" ] || todo+=("$RUN/$name/$which.pt")
    done
    [ -f "$RUN/eval/${name}_last_val_unseen.shuffled.metrics.json" ] || shuf+=("$RUN/$name/last.pt")
  done
  mkdir -p "$RUN/eval"
  local ev=("$PY" rpa.py eval --split val_seen,val_unseen --limit "$EVAL_LIMIT" --device "$DEVICE" --out-dir "$RUN/eval")
  as_given() { [ ${#todo[@]} = 0 ] || "${ev[@]}" "${todo[@]}" >> "$RUN/eval/log.txt"; }
  shuffled() { [ ${#shuf[@]} = 0 ] || "${ev[@]}" --shuffle-instructions "${shuf[@]}" >> "$RUN/eval/log_shuffled.txt"; }
  together as_given shuffled
}

# together F G: the stages of F beside those of G when LANES=2, else F's then G's. A failing stage stops its
# lane; the other goes on to its end, then train.sh stops with the failure's exit status.
together() {
  if [ "$LANES" = 1 ]; then "$1"; "$2"; return; fi
  local rc=0 a b
  ( lane "$1" ) & a=$!
  ( lane "$2" ) & b=$!
  wait "$a" || rc=$?
  wait "$b" || rc=$?
  [ $rc = 0 ] || exit $rc
}

# machine: one line for $RUN/machines.txt, where each invocation appends it: a seed reproduces, bit for bit, only
# on the same kind of CPU with the same threads (docs/reliability.md); and the code's commit that trained it.
machine() {
  local cpu code simd="no AVX2"
  cpu=$(sed -n 's/^model name[[:space:]]*: //p' /proc/cpuinfo 2>/dev/null | head -n 1) || true
  if grep -qw avx512f /proc/cpuinfo 2>/dev/null; then simd=AVX-512
  elif grep -qw avx2 /proc/cpuinfo 2>/dev/null; then simd=AVX2; fi
  if code=$(git describe --always 2>/dev/null); then  # train.sh runs in its own folder; dirty: its code alone
    git diff --quiet HEAD -- '*.py' train.sh requirements.txt 2>/dev/null || code=$code-dirty
  else code=unknown; fi
  echo "$(date -u +%FT%TZ) ${cpu:-unknown CPU}, $simd, $(nproc --all) cores," \
    "OMP_NUM_THREADS=${OMP_NUM_THREADS:-unset}, code ${code:-unknown}"
}

# use_seed SEED: the run folder $RUN of seed SEED, the flags COMMON to its stages, and RPA's (RPA and its controls).
use_seed() {
  RUN=$RUNS/$PRESET-$FTAG-s$1
  COMMON=(--preset "$PRESET" --features "$FEATURES" --seed "$1" --device "$DEVICE")
  RPA=(--phase rpa --reward discounted_success --init "$RUN/rl/last.pt")
}

# The paper's chain (Sec. 4.2): XE (student forcing), then model-free RL from it, then RPA from that model-free
# policy, each with w_SL restarting at 1. Each link starts from the previous phase's last checkpoint: no choice made
# on a validation split. Three controls start where RPA starts and train as many iterations with the same reward:
# RPA with its imagined trajectories tau' replaced by zeros (the same agent, predictor and training, only the
# model-based input removed), RPA with an untrained environment model, and "model-free RL, continued" (more
# training of RPA's start).
# With LANES=2 the stages run in two lanes, side by side, in three steps: the chain to model-free RL beside the
# environment model and teacher forcing; then RPA and tau' = 0 beside the untrained environment model and RL
# continued; then the ablations. Each stage's result does not depend on the order.
chain() { train xe_sample --phase xe --feedback sample
          train rl --phase rl --reward discounted_success --init "$RUN/xe_sample/last.pt"; }
beside_chain() { train envmodel --phase envmodel; train xe_teacher --phase xe --feedback teacher; }
lookahead() { train rpa "${RPA[@]}" --envmodel "$RUN/envmodel/last.pt" "${CONT[@]}"
              train rpa_zeros "${RPA[@]}" --imagination zeros --envmodel "$RUN/envmodel/last.pt" "${CONT[@]}"; }
beside_lookahead() { train rpa_untrained "${RPA[@]}" --imagination untrained "${CONT[@]}"
                     train rl_cont --phase rl --reward discounted_success --init "$RUN/rl/last.pt" "${CONT[@]}"; }
# Beyond the paper: the look-ahead that can see progress (rpa.py's Config.progress: the imagined reward from a
# progress head over the policy's [h; c] and the state, learnt online from the visited states), from the same start
# for as many iterations, and its two controls, each with the same progress head and loss: tau' = 0 (the head an
# auxiliary loss alone), and model-free RL, continued. Beside them: the oracles of RPA and of the variant (the
# simulator's true states in their look-ahead; support/imagine.py), with the variant's reward correlation (its gate).
progress() { train rpa_progress "${RPA[@]}" --progress true --envmodel "$RUN/envmodel/last.pt" "${CONT[@]}"
             train rpa_progress_zeros "${RPA[@]}" --progress true --imagination zeros \
               --envmodel "$RUN/envmodel/last.pt" "${CONT[@]}"; }
beside_progress() { train rl_cont_progress --phase rl --reward discounted_success --progress true \
                      --init "$RUN/rl/last.pt" "${CONT[@]}"
                    [ -n "${CHECKING:-}" ] || oracles rpa; }
oracles() {  # oracles NAME: support/imagine.py on NAME's last checkpoint over val_unseen, into $RUN/imagine_NAME
  local dir=$RUN/imagine_$1
  mkdir -p "$dir"
  stage "$dir/table.md" "$PY" -m support.imagine "$RUN/$1/last.pt" --split val_unseen --limit "$EVAL_LIMIT" \
    --device "$DEVICE" --out-dir "$dir"
}
# The ablations: Table 2's other three rewards, from the same XE model; RPA with the paper's stand-alone action
# predictor (on a preset whose RPA has it already, the paper's and smoke, skipped: it would be a copy of rpa). Two
# rewards beside the third and the predictor: the lanes' stage times are closest so (a reward's RL 22 min, the
# predictor's RPA 30 min on the 2-core machine, against 65 and 30 with the three rewards in one lane), and Table 2's
# row is complete before the predictor's RPA ends.
rewards=() predictor=()
if [[ " $ABLATION " =~ " "(1|rewards)" " ]]; then rewards=(rl_global rl_success rl_discounted); fi
if [[ " $ABLATION " =~ " "(1|predictor)" " ]]; then
  residual=$("$PY" -c 'import sys, rpa; print(rpa.make_config(sys.argv[1]).predictor_residual)' "$PRESET")
  if [ "$residual" = True ]; then predictor=(rpa_plain)
  else say "ABLATION=predictor: skipped, the $PRESET preset's RPA has the stand-alone predictor already (rpa)"; fi
fi
ablate() { local name; for name in "$@"; do case $name in
  rpa_plain) train rpa_plain "${RPA[@]}" --envmodel "$RUN/envmodel/last.pt" --predictor-residual false "${CONT[@]}";;
  *) train "$name" --phase rl --reward "${name#rl_}" --init "$RUN/xe_sample/last.pt";; esac; done; }
two_rewards() { ablate "${rewards[@]:0:2}"; }
third_and_predictor() { ablate "${rewards[@]:2}" "${predictor[@]}"; }

# pipeline SEED: every stage of one seed into $RUN.
pipeline() {
  use_seed "$1"
  mkdir -p "$RUN"
  machine >> "$RUN/machines.txt"
  local t_seed; t_seed=$(date +%s)
  say "seed $1 into $RUN: baselines (shortest, random, stop) on val_seen and val_unseen"
  local split agent
  for split in val_seen val_unseen; do
    for agent in shortest random stop; do
      stage "$RUN/baseline_${agent}_$split.json" last_line "$PY" -m support.r2r_tools eval --agent "$agent" --split "$split" --seed "$1"
    done
  done

  local names=(xe_teacher xe_sample rl rl_cont rpa rpa_zeros rpa_untrained)
  together chain beside_chain
  together lookahead beside_lookahead
  together progress beside_progress
  oracles rpa_progress
  together two_rewards third_and_predictor
  names+=(rpa_progress rpa_progress_zeros rl_cont_progress "${rewards[@]}" "${predictor[@]}")
  say "evaluation of ${names[*]} (best and last checkpoints; last with shuffled instructions)"
  evaluate "${names[@]}"

  say "NumPy inference of the RPA model, its best and last checkpoints (must equal PyTorch, ties apart)"
  for which in best last; do  # exported again only while a check of it is missing
    local check=$RUN/eval/numpy_rpa_$which
    [ -f "${check}_val_seen.metrics.json" ] && [ -f "${check}_val_unseen.metrics.json" ] &&
      [ -f "${check}_val_seen.parity.json" ] && [ -f "${check}_val_unseen.parity.json" ] ||
      "$PY" rpa.py export "$RUN/rpa/$which.pt" "$RUN/rpa/$which.npz" > /dev/null
    for split in val_seen val_unseen; do
      stage "${check}_$split.metrics.json" last_line "$PY" infer_numpy.py "$RUN/rpa/$which.npz" \
        --split "$split" --limit "$EVAL_LIMIT" --out "${check}_$split.results.json"
      # where the trajectories part, if they do: a float32 tie of two logits, or a difference (support/parity.py)
      stage "${check}_$split.parity.json" "$PY" -m support.parity "$RUN/rpa/$which.npz" --split "$split" \
        --limit "$EVAL_LIMIT" --pytorch "$RUN/eval/rpa_${which}_$split.results.json" \
        --numpy "${check}_$split.results.json"
    done
  done
  if fresh "$RUN" "$RUN"; then say "report of seed $1: no stage output newer than $RUN/results.md, kept as it was"
  else
    say "report of seed $1"
    "$PY" -m support.report "$RUN" --wall "$(( $(date +%s) - t_seed ))"
  fi
  say "done: $RUN/results.md"
}

# fresh OUT RUN...: OUT/results.md exists and no stage output of the RUNs (a baseline, a done.json, a metrics or parity
# file, an oracle's table.md)
# is newer: the report is redone only when something new was made (a rerun that trains nothing keeps the report and
# its wall time, "train.sh: N s", the time of the invocation that last made something), or when a report was cut
# short (results.md is its last file). After changing the report's code: python -m support.report RUN --wall N.
fresh() {
  local out=$1; shift
  [ -f "$out/results.md" ] &&
    [ -z "$(find "$@" \( -name 'baseline_*.json' -o -name done.json -o -name '*.metrics.json' -o -name '*.parity.json' \
      -o -name table.md \) \
      -newer "$out/results.md" -print -quit)" ]
}

# Before any work: every training stage of every seed that is done or resumable was made from what it would be now.
for s in "${seeds[@]}"; do
  ( CHECKING=1; use_seed "$s"
    chain; beside_chain; lookahead; beside_lookahead; progress; beside_progress
    ablate "${rewards[@]}" "${predictor[@]}" )
done

LANES=1
if [ ${#seeds[@]} -eq 1 ] && [ "$JOBS" -ge 2 ]; then
  # One seed, JOBS >= 2: its stages in two lanes (together), one torch thread each unless OMP_NUM_THREADS says
  # otherwise, as the seeds of a study run: on the 2-core machine the first study's seeds (steps 1 and 2) took
  # 91-112 min, against 156 min of stage times one after the other; the second study's, with step 3 (the progress
  # stages) and the oracles, about 3 h (docs/speed.md).
  LANES=2; export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
  pipeline "${seeds[0]}"
elif [ "$JOBS" -eq 1 ]; then
  for seed in "${seeds[@]}"; do pipeline "$seed"; done
else
  # JOBS seeds side by side, one torch thread each unless OMP_NUM_THREADS says otherwise: on the 2-core machine
  # two at one thread train 1.20x (rl) to 1.25x (rpa) the iterations per hour of one at two (docs/speed.md).
  export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}
  rc=0 pids=()
  for seed in "${seeds[@]}"; do
    if [ ${#pids[@]} -ge "$JOBS" ]; then wait "${pids[0]}" || rc=$?; pids=("${pids[@]:1}"); fi
    [ $rc = 0 ] || break  # a seed failed: start no other; the running ones go on to their end
    ( lane pipeline "$seed" ) &
    pids+=($!)
  done
  for pid in "${pids[@]}"; do wait "$pid" || rc=$?; done
  if [ $rc != 0 ]; then say "stopped: a seed failed with exit status $rc"; exit $rc; fi
fi
if [ ${#seeds[@]} -gt 1 ]; then
  dirs=(); for seed in "${seeds[@]}"; do dirs+=("$RUNS/$PRESET-$FTAG-s$seed"); done
  if fresh "$RUNS/$PRESET-$FTAG" "${dirs[@]}"; then say "report over seeds ${seeds[*]}: nothing new, kept as it was"
  else "$PY" -m support.report "${dirs[@]}" --out "$RUNS/$PRESET-$FTAG"; fi
  say "done: $RUNS/$PRESET-$FTAG/results.md (mean and standard deviation over seeds ${seeds[*]})"
fi

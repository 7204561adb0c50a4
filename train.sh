#!/usr/bin/env bash
# RPA (Wang et al., ECCV 2018) on R2R, end to end.
#   bash train.sh          set up, then run the whole pipeline for $PRESET (default cpu), per seed
#   bash train.sh test     set up, then run the test suite
# Settings (environment): PRESET=paper|cpu|smoke  FEATURES=geometry|none|resnet:PATH  SEEDS="0 1 2" (or SEED=0)
#                         DEVICE=auto|cpu|cuda  R2R_DATA=path/to/r2r  RUNS=runs
#                         ABLATION="rewards predictor" (Table 2's rewards; RPA with the paper's action predictor), 1: both
# Each seed runs into $RUNS/<preset>-<features>-s<seed>; with several seeds the report over them goes to
# $RUNS/<preset>-<features>. A killed run resumes where it stopped when started again with the same settings.
set -euo pipefail
cd "$(dirname "$0")"

# --- settings, checked before any work --------------------------------------------------------------------
PRESET=${PRESET:-cpu}; FEATURES=${FEATURES:-geometry}; SEEDS=${SEEDS:-${SEED:-0}}; DEVICE=${DEVICE:-auto}
ABLATION=${ABLATION:-0}
die() { echo "error: $*" >&2; exit 2; }
case "$PRESET" in paper|cpu|smoke) ;; *) die "PRESET=$PRESET: choose paper, cpu or smoke";; esac
case "$FEATURES" in
  geometry|none) FTAG=$FEATURES;;
  resnet:?*) FTAG=resnet-$(basename "${FEATURES#resnet:}" | sed 's/\.[^.]*$//; s/[^A-Za-z0-9_-]/_/g');;
  *) die "FEATURES=$FEATURES: choose geometry, none or resnet:PATH";;
esac
case "$DEVICE" in auto|cpu|cuda) ;; *) die "DEVICE=$DEVICE: choose auto, cpu or cuda";; esac
for a in $ABLATION; do case "$a" in 0|1|rewards|predictor) ;; *) die "ABLATION=$ABLATION: choose from 0, 1, rewards, predictor";; esac; done
for s in $SEEDS; do [[ "$s" =~ ^[0-9]{1,9}$ ]] || die "seed $s: seeds are integers from 0 to 999999999"; done
[ -n "${SEEDS// /}" ] || die "SEEDS is empty"

# --- set-up: use the current Python when it has everything, else a .venv -----------------------------
PY=${PYTHON:-python3}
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

# --- data ------------------------------------------------------------------------------------------------
if [ -z "${R2R_DATA:-}" ]; then
  if [ -f data/r2r/connectivity/scans.txt ]; then export R2R_DATA=data/r2r
  else "$PY" env_r2r.py download --dest data/r2r && export R2R_DATA=data/r2r; fi
fi

if [ "${1:-}" = "test" ]; then
  shift
  exec "$PY" -m pytest -q tests "$@"
fi

# Evaluation on the first EVAL_LIMIT instructions of each split (0: all); the smoke preset only checks the plumbing.
EVAL_LIMIT=${EVAL_LIMIT:-$([ "$PRESET" = smoke ] && echo 200 || echo 0)}
# RPA and "model-free RL, continued" both train this many iterations from the model-free RL model (0: the preset's).
CONT_ITERS=${CONT_ITERS:-$(case $PRESET in cpu) echo 1000;; *) echo 0;; esac)}
CONT=(); [ "$CONT_ITERS" != 0 ] && CONT=(--iters "$CONT_ITERS")
say() { echo "[$(date +%H:%M:%S)] $*" >&2; }

# train NAME ARGS...: one phase into $RUN/NAME; done when NAME/done.json exists; resumes a killed run.
train() {
  local name=$1; shift
  local dir=$RUN/$name
  if [ -f "$dir/done.json" ]; then say "$name: done, skipped"; return; fi
  local resume=(); [ -f "$dir/last.pt" ] && resume=(--resume)
  say "$name: training ($*)"
  local t0; t0=$(date +%s)
  "$PY" rpa.py train "${COMMON[@]}" --out "$dir" "${resume[@]}" "$@" > "$dir.out.tmp" || { rm -f "$dir.out.tmp"; exit 1; }
  local prev=0; [ -f "$dir/wall_s" ] && prev=$(cat "$dir/wall_s")
  echo $(( prev + $(date +%s) - t0 )) > "$dir/wall_s"
  "$PY" -c "import json,sys; json.dump({'seconds': int(open(sys.argv[1]+'/wall_s').read()), 'final': json.loads(open(sys.argv[2]).read().splitlines()[-1])}, open(sys.argv[1]+'/done.json.tmp','w'))" "$dir" "$dir.out.tmp"
  mv "$dir/done.json.tmp" "$dir/done.json"; rm -f "$dir.out.tmp"
}

# evaluate NAME...: greedy val_seen / val_unseen metrics of each run's best and last checkpoints, in one
# process; then the last checkpoints again with the instructions shuffled across episodes.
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
  [ ${#todo[@]} -eq 0 ] || "${ev[@]}" "${todo[@]}" > "$RUN/eval/log.txt"
  [ ${#shuf[@]} -eq 0 ] || "${ev[@]}" --shuffle-instructions "${shuf[@]}" > "$RUN/eval/log_shuffled.txt"
}

# pipeline SEED: every stage of one seed into $RUN.
pipeline() {
  RUN=${RUNS:-runs}/$PRESET-$FTAG-s$1
  COMMON=(--preset "$PRESET" --features "$FEATURES" --seed "$1" --device "$DEVICE")
  mkdir -p "$RUN"
  local t_seed; t_seed=$(date +%s)
  say "seed $1 into $RUN: baselines (shortest, random, stop) on val_seen and val_unseen"
  local split agent out
  for split in val_seen val_unseen; do
    for agent in shortest random stop; do
      out=$RUN/baseline_${agent}_$split.json
      [ -f "$out" ] || { "$PY" env_r2r.py eval --agent "$agent" --split "$split" --seed "$1" | tail -n 1 > "$out.tmp" && mv "$out.tmp" "$out"; }
    done
  done

  # The paper's chain (Sec. 4.2): XE (student forcing), then model-free RL from it, then RPA from that
  # model-free policy, each with w_SL restarting at 1. "Model-free RL, continued" trains the same model-free
  # policy for as many further iterations as RPA, so that RPA is compared with more training of its start.
  # Each link starts from the previous phase's last checkpoint: no choice made on a validation split.
  train xe_sample --phase xe --feedback sample
  train rl --phase rl --reward discounted_success --init "$RUN/xe_sample/last.pt"
  train envmodel --phase envmodel
  train rpa --phase rpa --reward discounted_success --init "$RUN/rl/last.pt" --envmodel "$RUN/envmodel/last.pt" "${CONT[@]}"
  train rl_cont --phase rl --reward discounted_success --init "$RUN/rl/last.pt" "${CONT[@]}"
  train xe_teacher --phase xe --feedback teacher
  local names=(xe_teacher xe_sample rl rl_cont rpa) r
  if [[ " $ABLATION " =~ " "(1|rewards)" " ]]; then  # Table 2: the other three rewards, from the same XE model
    for r in global success discounted; do train "rl_$r" --phase rl --reward "$r" --init "$RUN/xe_sample/last.pt"; names+=("rl_$r"); done
  fi
  if [[ " $ABLATION " =~ " "(1|predictor)" " ]]; then  # RPA with the paper's stand-alone action predictor
    train rpa_plain --phase rpa --reward discounted_success --init "$RUN/rl/last.pt" --envmodel "$RUN/envmodel/last.pt" \
      --predictor-residual false "${CONT[@]}"
    names+=(rpa_plain)
  fi
  say "evaluation of ${names[*]} (best and last checkpoints; last with shuffled instructions)"
  evaluate "${names[@]}"

  say "NumPy inference of the RPA model (must equal PyTorch)"
  "$PY" rpa.py export "$RUN/rpa/best.pt" "$RUN/rpa/best.npz" > /dev/null
  for split in val_seen val_unseen; do
    out=$RUN/eval/numpy_rpa_best_$split.metrics.json
    if [ ! -f "$out" ]; then
      "$PY" infer_numpy.py "$RUN/rpa/best.npz" --split "$split" --limit "$EVAL_LIMIT" --out "$RUN/eval/numpy_rpa_best_$split.results.json" > "$out.log"
      tail -n 1 "$out.log" > "$out.tmp" && mv "$out.tmp" "$out"
    fi
  done
  say "report of seed $1"
  "$PY" report.py "$RUN" --wall "$(( $(date +%s) - t_seed ))"
  say "done: $RUN/results.md"
}

dirs=()
for seed in $SEEDS; do pipeline "$seed"; dirs+=("$RUN"); done
if [ ${#dirs[@]} -gt 1 ]; then
  out=${RUNS:-runs}/$PRESET-$FTAG
  "$PY" report.py "${dirs[@]}" --out "$out"
  say "done: $out/results.md (mean and standard deviation over seeds $SEEDS)"
fi

#!/usr/bin/env bash
# The 100k-step results campaign (results/<task>-100k): LFF-DS and DS, seeds 0-3, on Parking, then
# on Country Road; then Flat and Positional+DS on both, alternating with LFF-DS and DS on Highway;
# then Flat and Positional+DS on Highway; each run 100k steps, checkpointed with its replay buffer
# (every 10k until 2026-12-25, every 2k since) and evaluated every 10k (Highway: 20k); then issue
# 53's four 50k SIREN+DS runs on Parking (results/parking-50k); then issue 55's 200k LFF-DS and DS
# runs on Parking and Country Road (results/<task>-200k), alternating with SIREN+DS on the three
# tasks; then issue 54's CNN.
#
#   bash results/campaign.sh start     # run or resume every unfinished run, two at a time
#                                      # (PARALLEL=1: one; ONLY=REGEX: those whose names match),
#                                      # one thread each
#   bash results/campaign.sh status    # each run's state: done, at step N, not started
#   bash results/campaign.sh collect   # copy the runs' small files and logs into
#                                      # results/<task>-<steps>k/ (then commit them)
#   bash results/campaign.sh command RUN  # RUN's commit, evaluation interval, steps, options
#   bash results/campaign.sh check RUN FOLDER  # whether FOLDER holds a whole run of RUN as queued
#   bash results/campaign.sh watch FOLDER PID  # issue 53's collapse measure on the checkpoints
#                                      # the run in FOLDER (process PID) writes, one per 10k;
#                                      # `start` runs it beside each SIREN+DS run
#
# Each run runs from its group's commit (COMMIT below, recorded in its config.json), checked out as
# a git worktree outside the repository ($CAMPAIGN/code-COMMIT), so that work on main cannot change
# the running code; the run folders live in $CAMPAIGN (default $HOME/lffds-campaign), each with its
# log.txt. A run found with a checkpoint is resumed, one without is started from step 0 (a new
# machine starts over), one with agent.pt is done, and so is one whose agent.pt is committed under
# results/ (`start` copies its small files into $CAMPAIGN). Ctrl-C or SIGTERM to this script's
# process group stops the runs with a checkpoint each; `start` again continues them.
set -euo pipefail
shopt -s inherit_errexit  # set -e also inside $(...)
REPO=$(cd "$(dirname "$0")/.." && pwd)
CAMPAIGN=${CAMPAIGN:-$HOME/lffds-campaign}
STEPS=100000
# steps between a run's checkpoints, each at an episode end, new or resumed: a machine that goes
# away loses at most about this much of each run (at 10k, until 2026-12-25, a session's end cost
# each run 5k steps on average). The cadence does not change training, nor does resuming from an
# episode end with another one (the test of resuming from an episode end; measured the same at
# 8033e5c, 36c2038 and ca74016 on 2026-12-25).
CHECKPOINT_EVERY=2000
# issue 53's collapse measure (watch): on the first checkpoint past each multiple of this, as the
# runs of the 10k cadence were measured
MEASURE_EVERY=10000
# runs at once, one core each (PARALLEL=1 leaves a core to other work)
PARALLEL=${PARALLEL:-2}
case $PARALLEL in
  [1-9]) ;;
  *) echo "campaign.sh: PARALLEL=$PARALLEL is not accepted: expected 1-9" >&2; exit 2 ;;
esac
# what results/ keeps of a run, with agent.pt once it is done
SMALL=(config.json evals.csv train.csv)
# in results/<task>-100k/README.md
BEGIN="<!-- the runs' states: collect writes from here -->" END="<!-- to here -->"
# The groups of runs, their commits and evaluation intervals. Parking's LFF-DS and DS started at
# 8033e5c; Country Road's run from 36c2038, which has 4ba6b9d's evaluation (a fixed batch of 100
# rows, so that each evaluation episode depends on its seed alone; training is the same at both).
# Flat and Positional+DS (Tables II and V) run from 93df418, whose Deep Sets sum runs phi on the
# present rows alone, alternating tasks seed by seed; Highway's LFF-DS and DS from 3128db9, whose
# simulator is highway-env's at 2.5x its speed, evaluated every 20k steps (200 episodes; 500 at
# 100k). The Tables' runs and Highway's alternate: one of each queue, then the next. Then Highway's
# Flat and Positional+DS (Tables II and V), from ca74016 (training as at 93df418: Parking's and
# Country Road's Positional+DS s2 replayed there the same first train.csv rows; its config.json
# names the CPU's family and model), alternating.
# task-extractor-seed, in the order they start: extractors alternate, so partial results pair up
RUNS=()
# each run's commit, evaluation interval, steps (default STEPS) and further lffds.py options
declare -A COMMIT=() EVERY=() STEPS_OF=() OPTIONS=()
add() { RUNS+=("$1"); COMMIT[$1]=$2; EVERY[$1]=$3; STEPS_OF[$1]=${4:-$STEPS}; OPTIONS[$1]=${5:-}; }
for env in parking countryroad; do for seed in 0 1 2 3; do for ex in lffds ds; do
  add "$env-$ex-s$seed" "$([ $env = parking ] && echo 8033e5c || echo 36c2038)" 10000
done; done; done
tables=() highway=()
for seed in 0 1 2 3; do
  for env in parking countryroad; do for ex in flat positional; do
    tables+=("$env-$ex-s$seed")
  done; done
  for ex in lffds ds; do highway+=("highway-$ex-s$seed"); done
done
for k in "${!tables[@]}"; do
  add "${tables[k]}" 93df418 10000
  if [ "$k" -lt ${#highway[@]} ]; then add "${highway[k]}" 3128db9 20000; fi
done
for seed in 0 1 2 3; do
  add "highway-flat-s$seed" ca74016 20000; add "highway-positional-s$seed" ca74016 20000
done
# Runs that `start` leaves out until their issue decides how they run ("held for ...": none now)
declare -A HELD=()
# Issue 53's choice of SIREN's reading (results/parking-50k): Parking SIREN+DS seeds 1 and 2 of
# omega_0 30 in every sine layer (SIREN's own) and of omega_0 1 after the first, 50k steps each,
# from 92fe2a2 (the first commit with --siren-omega; its training replays ca74016's bit for bit,
# test_seeded_training_replays_the_campaign_commit_bit_for_bit). Both readings held on both seeds,
# so the default stays omega_0 30 (`python results/siren_updates.py --verdict results/parking-50k`).
# task-extractor-seed-reading: the reading's options follow the seed
for seed in 1 2; do for omega in 30 1; do
  add "parking-siren-s$seed-omega$omega" 92fe2a2 10000 50000 "--siren-omega $omega"
done; done
# Issue 55's 200k horizon (results/<task>-200k): LFF-DS and DS on Parking and Country Road, seeds
# 0-3, each at its 100k run's commit, so that its first ten evaluations are its 100k run's. The
# 100k runs' checkpoints were lost with the machine that trained them (2026-12-24), so each is
# trained again from step 0; a machine that still holds one's 100k checkpoint.pt can put it in
# the 200k run's folder first, and `start` resumes it. Extractors alternate, then tasks, seed by
# seed. They alternate with Table V's SIREN+DS of the default reading (issue 53: omega_0 30, at
# ca74016 as Highway's Flat and Positional+DS; Parking's seed 0, which diverged at 30-40k and
# stopped at 59k, is trained again from step 0 to 100k), tasks alternating seed by seed.
long=() siren=()
for seed in 0 1 2 3; do
  for env in parking countryroad; do for ex in lffds ds; do long+=("$env-$ex-s$seed-200k"); done; done
  for env in parking countryroad highway; do siren+=("$env-siren-s$seed"); done
done
for k in "${!long[@]}"; do
  add "${long[k]}" "${COMMIT[${long[k]%-200k}]}" 10000 200000  # its 100k run's commit
  if [ "$k" -lt ${#siren[@]} ]; then
    env=${siren[k]%%-*}
    add "${siren[k]}" ca74016 "$([ $env = highway ] && echo 20000 || echo 10000)"
  fi
done
# Issue 54's CNN (Table II's first row) on the three tasks, seeds 0-3, from ca74016 as Highway's
# Flat and Positional+DS (Table III's convolutions, grid cells 1 m on the cone tasks, 3 m on
# Highway), tasks alternating seed by seed
for seed in 0 1 2 3; do for env in parking countryroad highway; do
  add "$env-cnn-s$seed" ca74016 "$([ $env = highway ] && echo 20000 || echo 10000)"
done; done

# RUN's folder under results/: results/<task>-<its steps in thousands>k/RUN
kept() { echo "$REPO/results/${1%%-*}-$((STEPS_OF[$1] / 1000))k/$1"; }

# done (here, or its agent.pt committed under results/, as start counts it) | at step N | not
# started
state() {  # RUN [its folder, default $CAMPAIGN/RUN]
  local dir=${2:-$CAMPAIGN/$1}
  local held=${HELD[$1]:+${HELD[$1]}: }  # a held run's state says so first
  if [ -f "$dir/agent.pt" ] || [ -f "$(kept "$1")/agent.pt" ]; then echo done
  elif [ -f "$dir/evals.csv" ]; then
    local step= ev
    if [ -f "$dir/train.csv" ]; then
      step=$(tail -n +2 "$dir/train.csv" | tail -1 | cut -d, -f1)
    fi
    ev=$(tail -n +2 "$dir/evals.csv" | tail -1 | cut -d, -f1,3)
    echo "${held}at step ${step:-0} (last episode end); last evaluation (step,return): ${ev:-none}"
  else echo "${held}not started"; fi
}

# FOLDER KEY...: those settings of a run folder's config.json, joined by " | " ("?" where missing;
# the commit to 7 characters)
settings() {
  python3 -c 'import json, sys
c = json.load(open(sys.argv[1]))
print(" | ".join(str(c.get(k) or "?")[:7 if k == "commit" else None] for k in sys.argv[2:]))' \
    "$1/config.json" "${@:2}"
}

# RUN FOLDER: nothing if FOLDER holds a whole run of RUN (SMALL's files, and a config.json of RUN's
# env, extractor, seed, steps, commit and options as the queue has them); else why not, one line,
# and status 1
foreign() {
  local missing=() f
  for f in "${SMALL[@]}"; do [ -f "$2/$f" ] || missing+=("$f"); done
  if [ ${#missing[@]} -gt 0 ]; then echo "no ${missing[*]}"; return 1; fi
  python3 -c 'import json, sys
run, path, commit, steps, options = sys.argv[1:]
env, extractor, seed = run.split("-")[:3]
want = {"env": env, "extractor": extractor, "seed": int(seed[1:]), "steps": int(steps)}
words = options.split()
for flag, value in zip(words[::2], words[1::2]):  # --siren-omega 1: siren_omega 1.0
    want[flag[2:].replace("-", "_")] = float(value)
try:
    config = json.load(open(path, encoding="utf-8"))
    assert isinstance(config, dict)
except (OSError, ValueError, AssertionError):
    sys.exit(f"{path} holds no run settings")
differ = [f"{k} {config.get(k)!r} (queued: {v!r})" for k, v in want.items() if config.get(k) != v]
got = config.get("commit")
if not (isinstance(got, str) and got.startswith(commit)):
    differ.append(f"commit {got!r} (queued: {commit})")
if differ:
    sys.exit(f"{path} is not the queued {run}: " + ", ".join(differ))' \
    "$1" "$2/config.json" "${COMMIT[$1]}" "${STEPS_OF[$1]}" "${OPTIONS[$1]}" 2>&1 || return 1
}

main() {  # parsed whole before it runs: editing this file cannot change a campaign in progress
case ${1:-} in
start)
  [ $# -eq 1 ] || {
    echo "campaign.sh start takes no argument: each task's commit is COMMIT in $0" >&2; exit 2
  }
  # on a new machine, before anything is made: without the requirements every run of the queue
  # would fail at its import, one after the other
  python -c 'import numpy, torch, gymnasium, highway_env' 2> /dev/null || {
    echo "campaign.sh start: python cannot import the requirements; first" \
      "pip install -r $REPO/requirements.txt" >&2; exit 2
  }
  mkdir -p "$CAMPAIGN"
  for run in "${RUNS[@]}"; do  # a run finished and committed on another machine is done here too
    kept=$(kept "$run")
    if [ -f "$kept/agent.pt" ] && [ ! -f "$CAMPAIGN/$run/agent.pt" ]; then
      mkdir -p "$CAMPAIGN/$run"; (cd "$kept" && cp "${SMALL[@]}" agent.pt "$CAMPAIGN/$run/"); fi
  done
  for commit in $(printf '%s\n' "${COMMIT[@]}" | sort -u); do
    [ -d "$CAMPAIGN/code-$commit" ] ||
      git -C "$REPO" worktree add --detach "$CAMPAIGN/code-$commit" "$commit"
  done
  for run in "${RUNS[@]}"; do
    [[ $run =~ ${ONLY:-.} ]] || continue  # ONLY=REGEX: the runs whose names match it alone
    # no blank at the end of a line: xargs -L joins such a line with the next (a run without
    # options then took the following runs' lines as its options, and they never ran)
    if [ ! -f "$CAMPAIGN/$run/agent.pt" ] && [ -z "${HELD[$run]:-}" ]; then
      options=${OPTIONS[$run]}
      echo "$run ${COMMIT[$run]} ${EVERY[$run]} ${STEPS_OF[$run]}${options:+ $options}"
    fi
  done |
  xargs -P "$PARALLEL" -L 1 sh -c '
    run=$0; every=$2; steps=$3; dir='"$CAMPAIGN"'/$run; mkdir -p "$dir"
    cd '"$CAMPAIGN"'/code-$1; shift 3; options=$*
    set -- $(echo "$run" | tr - " ")
    # a SIREN+DS run: its watcher measures its checkpoints before the next replaces them ($$ is
    # this shell, which exec makes the run)
    if [ "$2" = siren ]; then
      bash '"$REPO"'/results/campaign.sh watch "$dir" $$ >> "$dir/watch.txt" 2>&1 < /dev/null &
    fi
    if [ -f "$dir/checkpoint.pt" ]; then
      exec python lffds.py --resume --out "$dir" --threads 1 \
        --checkpoint-every '"$CHECKPOINT_EVERY"' >> "$dir/log.txt" 2>&1
    fi
    exec python lffds.py --env "$1" --extractor "$2" --seed "${3#s}" --steps "$steps" $options \
      --eval-every "$every" --checkpoint-every '"$CHECKPOINT_EVERY"' --save-buffer --threads 1 \
      --out "$dir" >> "$dir/log.txt" 2>&1'
  ;;
status)
  for run in "${RUNS[@]}"; do printf '%-26s %s\n' "$run" "$(state "$run")"; done ;;
# RUN's commit, evaluation interval, steps and further lffds.py options, as `start` runs it
# (results/device.py runs it so on a GPU)
command)
  if [ $# -ne 2 ] || [ -z "${COMMIT[$2]:-}" ]; then
    echo "campaign.sh command: ${2:+$2 is not accepted: }expected one run of the queue" \
      "(campaign.sh status lists them)" >&2; exit 2
  fi
  echo "${COMMIT[$2]} ${EVERY[$2]} ${STEPS_OF[$2]}${OPTIONS[$2]:+ ${OPTIONS[$2]}}" ;;
# nothing if FOLDER holds a whole run of RUN as queued (foreign), else why not, one line, status 1
# (results/device.py import checks a run trained elsewhere so)
check)
  if [ $# -ne 3 ]; then
    echo "campaign.sh check: expected RUN FOLDER, RUN one run of the queue" >&2; exit 2
  elif [ -z "${COMMIT[$2]:-}" ]; then
    echo "campaign.sh check: $2 is not accepted: expected one run of the queue" \
      "(campaign.sh status lists them)" >&2; exit 2
  fi
  if ! why=$(foreign "$2" "$3"); then echo "$why" >&2; exit 1; fi ;;
# Issue 53's collapse measure (results/siren_updates.py --median-q: the critic's median Q over the
# buffer) on the first checkpoint.pt past each multiple of MEASURE_EVERY steps that the run in
# FOLDER writes, looking every WATCH_POLL seconds (default 5) while its process PID lives, and on
# its last checkpoint once the process has ended (the run's last step, past every episode end in
# train.csv): a row each in FOLDER/median_q.csv (which collect copies), the printed line in
# median_q.md. A checkpoint is replaced by the next, so a row not taken then is lost for good; the
# measure reads a hard link of it, which the run's next atomic write (os.replace) leaves whole.
# While the run lives, a checkpoint's step is the last row of train.csv when it appears (it is
# written at that episode's end).
watch)
  if [ $# -ne 3 ] || [ ! -d "$2" ] || ! [[ $3 =~ ^[0-9]+$ ]]; then
    echo "campaign.sh watch: ${2:+$2 ${3:-}: }expected a run FOLDER and its process's PID" >&2
    exit 2
  fi
  poll=${WATCH_POLL:-5}
  if ! [[ $poll =~ ^[0-9]+([.][0-9]+)?$ ]]; then
    echo "campaign.sh watch: WATCH_POLL=$poll is not accepted: expected seconds, a number" >&2
    exit 2
  fi
  dir=$(cd "$2" && pwd) pid=$3 seen=  # absolute: the measure runs from the repository root
  cd "$REPO"
  # the measure of checkpoint.pt: while the run lives, if it is new since the last look (a new
  # inode each write) and the first past a multiple of MEASURE_EVERY; with "ended", whichever is
  # there (a step measured before is not appended again)
  probe() {
    local now step measured
    [ -f "$dir/checkpoint.pt" ] || return 0
    if [ "${1:-}" != ended ]; then
      now=$(stat -c '%i %Y' "$dir/checkpoint.pt" 2> /dev/null) || return 0
      [ "$now" != "$seen" ] || return 0
      seen=$now
      step=$(tail -n 1 "$dir/train.csv" 2> /dev/null | cut -d, -f1) || true
      measured=$(tail -n +2 "$dir/median_q.csv" 2> /dev/null | tail -n 1 | cut -d, -f1) || true
      [[ $step =~ ^[0-9]+$ ]] || step=0
      [[ $measured =~ ^[0-9]+$ ]] || measured=0
      [ $((step / MEASURE_EVERY)) -gt $((measured / MEASURE_EVERY)) ] || return 0
    fi
    ln -f "$dir/checkpoint.pt" "$dir/q-probe.pt" || return 0
    nice -n 5 python results/siren_updates.py --median-q "$dir/q-probe.pt" \
      --append "$dir/median_q.csv" 2>&1 | tail -n 1 >> "$dir/median_q.md" || true
    rm -f "$dir/q-probe.pt"
  }
  while kill -0 "$pid" 2> /dev/null; do probe; sleep "$poll"; done
  probe ended ;;
# the small files (no checkpoint, no buffer), and in each task's README.md the runs' states between
# its marks
collect)
  refused=$(mktemp)  # what could not be copied, a line each
  trap 'rm -f "$refused"' EXIT
  # each results folder (results/<task>-<steps>k) of the queue, in its order, with its runs
  folders=() declare -A runs_in=()
  for run in "${RUNS[@]}"; do
    folder=$(dirname "$(kept "$run")")
    [ -n "${runs_in[$folder]:-}" ] || folders+=("$folder")
    runs_in[$folder]+="$run "
  done
  for folder in "${folders[@]}"; do
    read -ra mine <<< "${runs_in[$folder]}"
    started=
    for run in "${mine[@]}"; do [ ! -f "$CAMPAIGN/$run/config.json" ] || started=1; done
    [ -n "$started" ] || continue  # no run of this folder has started
    readme=$folder/README.md
    mkdir -p "$(dirname "$readme")"
    # the rates of runs finished on another machine (no log.txt here)
    old=$(cat "$readme" 2>/dev/null || true)
    block=$({
      echo "$BEGIN"; echo
      echo "The runs' states ($(date -u +%F), \`bash results/campaign.sh collect\`):"; echo
      echo "| run | state | commit | hardware | rate of its last progress line |"
      echo "|---|---|---|---|---|"
      for run in "${mine[@]}"; do
        src=$CAMPAIGN/$run; dst=$(kept "$run") again=
        if [ -f "$src/config.json" ] && ! why=$(foreign "$run" "$src"); then
          echo "campaign.sh collect: $src not copied: $why" >> "$refused"
        elif [ -f "$dst/agent.pt" ] && [ -f "$src/config.json" ]; then
          # committed and finished: kept as it is
          same=1
          for f in "${SMALL[@]}" agent.pt; do
            if ! cmp -s "$src/$f" "$dst/$f"; then
              echo "campaign.sh collect: $src not copied: its $f differs from that of the" \
                "finished run committed in $dst, which is never replaced" >> "$refused"
              same=
              break
            fi
          done
          # issue 53's collapse measure, taken on its checkpoints after they were written
          if [ -n "$same" ] && [ -f "$src/median_q.csv" ]; then cp "$src/median_q.csv" "$dst/"; fi
        elif [ -f "$src/config.json" ] && [ -f "$dst/evals.csv" ] &&
             [ "$(wc -l < "$src/evals.csv")" -lt "$(wc -l < "$dst/evals.csv")" ]; then
          # a run started again on a new machine leaves a further-evaluated committed copy as it
          # is until it is as far, and its row describes that copy (its files, hardware and
          # rate), with where the new one stands
          again="; started again from step 0 on $(settings "$src" hardware): $(state "$run")"
        elif [ -f "$src/config.json" ]; then
          mkdir -p "$dst"
          (cd "$src" && cp "${SMALL[@]}" "$dst/")
          # its rate lines, which results/run_cost.py splits into training and evaluation time
          if [ -f "$src/log.txt" ]; then cp "$src/log.txt" "$dst/"; fi
          if [ -f "$src/median_q.csv" ]; then cp "$src/median_q.csv" "$dst/"; fi
          if [ -f "$src/agent.pt" ]; then cp "$src/agent.pt" "$dst/"; fi
        fi
        # the row: what is committed now (copied or not)
        if [ ! -f "$dst/config.json" ]; then
          state="not started"
          if [ -f "$src/config.json" ]; then state="not copied: see collect's message"; fi
          echo "| $run | $state | | | |"
          continue
        fi
        if [ -f "$dst/log.txt" ]; then
          rate=$(grep -o '[0-9.]* steps/s' "$dst/log.txt" | tail -1 || true)
        else  # finished on another machine before logs were kept
          rate=$(grep -F "| $run |" <<< "$old" | grep -o '[0-9.]* steps/s' | tail -1 || true)
        fi
        echo "| $run | $(state "$run" "$dst")$again | $(settings "$dst" commit hardware) |" \
          "${rate:-} |"
      done
      echo; echo "$END"; })
    # the block between the marks is replaced, the rest of README.md kept; a new README.md is the
    # block alone
    python3 -c 'import sys
path, name, begin, end, block = sys.argv[1:]
try:
    text = open(path, encoding="utf-8").read()
except FileNotFoundError:
    text = f"# {name}\n\n{begin}\n{end}\n"
if begin not in text or end not in text:
    sys.exit(f"{path}: no {begin!r} ... {end!r} to put the states between")
head, rest = text.split(begin, 1)
open(path, "w", encoding="utf-8").write(head + block + rest.split(end, 1)[1])' \
      "$readme" "$(basename "$folder")" "$BEGIN" "$END" "$block"
  done
  if [ -s "$refused" ]; then cat "$refused" >&2; exit 1; fi ;;
*)
  sed -n '2,/^[^#]/{/^#/p}' "$0"; exit 2 ;;  # the comment at the top
esac
}
# one line, read whole before it runs: a file edited in place while a campaign runs cannot run on
# after main returns
main "$@"; exit

#!/usr/bin/env bash
# The README's speed figures: `python lffds.py --env E --extractor X --bench --threads T` of this
# checkout and of an older commit, side by side in one sitting, alternating (new, old, new, old,
# ...), for every task, every agent and one and two threads. The figures need idle cores: stop
# other work first (SIGSTOP a training run, SIGCONT after).
#
#   bash results/speed.sh OLD_COMMIT [ROUNDS] [ENVS] [EXTRACTORS] [THREADS] > speed.txt
#
# One line a bench: round env extractor threads version updates_per_s env_steps_per_s adapter_ratio
# (Highway's adapter against highway-env's own loop, where that version's bench prints it; "-"
# otherwise). The old commit is checked out as a temporary git worktree, removed at the end.
set -euo pipefail
REPO=$(cd "$(dirname "$0")/.." && pwd)
old=${1:?"usage: bash results/speed.sh OLD_COMMIT [ROUNDS] [ENVS] [EXTRACTORS] [THREADS]"}
rounds=${2:-2}
envs=${3:-"parking countryroad highway"}
extractors=${4:-"lffds ds flat cnn positional siren"}
threads=${5:-"1 2"}
tree=$(mktemp -d)/old
git -C "$REPO" worktree add --detach "$tree" "$old" > /dev/null 2>&1
trap 'git -C "$REPO" worktree remove --force "$tree"' EXIT
cpu=$(lscpu | sed -n 's/^Model name: *//p; s/^CPU family: */family /p; s/^Model: */model /p' |
  paste -sd' ')
echo "# $(date -u +%FT%TZ), $cpu, $(nproc) CPUs, new $(git -C "$REPO" rev-parse --short HEAD)," \
  "old $old"
echo "round env extractor threads version updates_per_s env_steps_per_s adapter_ratio"
for round in $(seq "$rounds"); do for env in $envs; do for ex in $extractors; do
for t in $threads; do
  for version in new old; do
    dir=$REPO; [ $version = old ] && dir=$tree
    out=$(cd "$dir" && python lffds.py --env "$env" --extractor "$ex" --bench --threads "$t" 2>&1)
    updates=$(grep -o 'updates_per_s=[0-9.]*' <<< "$out" | cut -d= -f2)
    steps=$(grep -o 'env_steps_per_s=[0-9.]*' <<< "$out" | cut -d= -f2)
    ratio=$(grep -o 'the adapter x[0-9.]*' <<< "$out" | cut -dx -f2 || true)
    echo "$round $env $ex $t $version ${updates:-?} ${steps:-?} ${ratio:--}"
  done
done; done; done; done

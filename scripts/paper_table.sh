#!/usr/bin/env bash
# The paper's table on the test worlds: every controller (the paper's baselines, expo's agents,
# two exposures held far off) on three worlds of each scene (seeds 21-23, docs/seeds.md: nobody
# tuned on them), judged by ORB-SLAM3 at the paper's 512x384, two runs a cell. Rows over worlds
# follow `common/evaluation/src/verdict.rs`. It prints its expected time first, keeps every judged cell in
# OUT/<part>/cells/ (a kill loses at most the cells in flight; running it again picks up where it
# stopped), and ends by writing OUT/results.md (`expo eval results`).
#
#   scripts/paper_table.sh [OUT]        default OUT: out/paper-table
#
# Environment (each optional): EXPO_TEST_SEEDS ("21 22 23"), EXPO_REPEATS (2), EXPO_BRACKETS
# (300), EXPO_SIZE (512x384), EXPO_JUDGE (orbslam3; expo for its own VO), EXPO_TEST_DATA
# (data/test-<size>), EXPO_CONTROLLERS (the list below), EXPO_SCENES_X1 ("switch tunnel corridor"),
# EXPO_SCENES_X2 ("corridor courtyard parking"), EXPO_SKIP_SETUP=1 (no set-up, no build: the
# binary in target/release as it is), EXPO_BIN (another expo binary).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
if [ "${EXPO_SKIP_SETUP:-0}" != 1 ]; then
  bash scripts/setup.sh
  cargo build --release --workspace --bins
fi
expo="${EXPO_BIN:-$root/target/release/expo}"
out="${1:-$root/out/paper-table}"
seeds="${EXPO_TEST_SEEDS:-21 22 23}"
repeats="${EXPO_REPEATS:-2}"
brackets="${EXPO_BRACKETS:-300}"
size="${EXPO_SIZE:-512x384}"
judge="${EXPO_JUDGE:-orbslam3}"
data="${EXPO_TEST_DATA:-$root/data/test-$size}"
x1="${EXPO_SCENES_X1:-switch tunnel corridor}"
x2="${EXPO_SCENES_X2:-corridor courtyard parking}"
methods="builtin,shim,zhang,kim,zhang24"
for agent in drl-stat drl-feat drl-pose bc-zhang24; do methods="$methods,policy:$root/models/$agent.safetensors"; done
# Two exposures held far off (1 ms, 20 ms): on a row where exposure decides, both are out of the
# leading group; a row where one is in is a row exposure does not decide.
methods="${EXPO_CONTROLLERS:-$methods,fixed:1000,fixed:20000}"
vocab="$root/data/vocabulary/orbvoc-expo.txt"
judge_args=(--judge "$judge" --repeats "$repeats")
if [ "$judge" = orbslam3 ]; then
  if [ ! -f "$vocab" ]; then
    # The demo's vocabulary: the agents' training scenes only (seed 1) and the BorealHDR sample.
    for scene in corridor tunnel courtyard; do
      "$expo" dataset generate --if-stale --scene "$scene" --brackets 300 --seed 1 --out "$root/data/synthetic/$scene" >/dev/null
    done
    "$expo" vo vocabulary --seq "$root/data/synthetic/corridor" --seq "$root/data/synthetic/tunnel" \
      --seq "$root/data/synthetic/courtyard" --seq "$root/../shared/data/borealhdr_sample" --out "$vocab"
  fi
  judge_args+=(--vocab "$vocab")
fi
seqs() {
  for scene in $1; do for seed in $seeds; do printf -- '--seq\n%s\n' "$data/$scene-s$seed"; done; done
}
mapfile -t seq_x1 < <(seqs "$x1")
mapfile -t seq_x2 < <(seqs "$x2")
# The worlds (about 25 s each at 512x384; kept where generator.txt says they are current).
for scene in $(printf '%s\n' $x1 $x2 | sort -u); do
  for seed in $seeds; do
    "$expo" dataset generate --if-stale --scene "$scene" --brackets "$brackets" --seed "$seed" --size "$size" \
      --out "$data/$scene-s$seed" >/dev/null
  done
done
part() { # part NAME SPEED SEQ-ARGS... : one table
  local name="$1" speed="$2"
  shift 2
  "$expo" eval table "$@" --speeds "$speed" --size "$size" --controllers "$methods" "${judge_args[@]}" \
    --out "$out/$name" "${plan[@]}"
}
# First what it will take (cells judged before are not counted again).
plan=(--plan)
part x1 1 "${seq_x1[@]}"
part x2 2 "${seq_x2[@]}"
plan=()
started=$(date +%s)
part x1 1 "${seq_x1[@]}" >/dev/null
part x2 2 "${seq_x2[@]}" >/dev/null
"$expo" eval results --table "$out/x1/table.json" --table "$out/x2/table.json" --out "$out/results.md"
echo "paper table: $(( ($(date +%s) - started + 30) / 60 )) min; $out/results.md, $out/x1/table.md, $out/x2/table.md"

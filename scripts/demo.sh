#!/usr/bin/env bash
# The main job, under 25 minutes on a fresh 2-core machine (build included): set-up, build,
# generate the synthetic scenes, render contact sheets, train a small policy with a learner and
# two actors over Zenoh, compare it with the baselines on a scene it never saw, and the SHORT
# table: three rows of one test world at 256x192, one ORB-SLAM3 run a cell. The paper's table,
# three worlds a row at 512x384 with its verdict, is scripts/paper_table.sh (about 55 minutes
# more). Outputs land in out/demo/.
set -euo pipefail
demo_started=$(date +%s)
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
cd "$root"
cargo build --release --workspace --bins
expo="$root/target/release/expo"
data="${EXPO_DATA:-$root/data/synthetic}"
out="$root/out/demo"
brackets="${EXPO_DEMO_BRACKETS:-300}"
mkdir -p "$out"
# --if-stale: kept where generator.txt says it is this very generation, remade where a scene
# changed since (or the settings differ).
for scene in corridor tunnel switch courtyard; do
  "$expo" dataset generate --if-stale --scene "$scene" --brackets "$brackets" --seed 1 --out "$data/$scene"
  "$expo" dataset check "$data/$scene" >/dev/null
  cp "$data/$scene/contact_sheet.png" "$out/$scene-brackets.png"
  "$expo" sim render --seq "$data/$scene" --exposure-us 2000 --out "$out/$scene-2ms" >/dev/null
  cp "$out/$scene-2ms/contact_sheet.png" "$out/$scene-rendered-2ms.png"
done
"$expo" crf validate --seq "$data/corridor" --json > "$out/crf-validate-corridor.json"
# A small policy trained on two scenes by a learner and two actor processes over Zenoh (about a
# minute; `expo monitor` in another terminal shows the nodes), then compared on a scene it never
# saw. A fresh run each time (the learner would otherwise resume from its last checkpoint).
rm -rf "$out/train"
sed "s#\.\./data/synthetic#$data#g" "$root/configs/demo.toml" > "$out/demo-launch.toml"
"$expo" train --launch "$out/demo-launch.toml" --out "$out/train" --budget-minutes 4
"$expo" eval compare --seq "$data/switch" --reward feat --out "$out/compare-switch" \
  --controllers "builtin,shim,zhang,fixed:3000,policy:$out/train/policy.safetensors"
# ORB-SLAM3's vocabulary (the paper's judge; its ORBvoc.txt cannot be downloaded here), made from
# the agents' training scenes only: corridor, tunnel and courtyard at seed 1 and the BorealHDR
# sample (about 5 s).
vocab="$root/data/vocabulary/orbvoc-expo.txt"
if [ ! -f "$vocab" ] || [ "$data/corridor/generator.txt" -nt "$vocab" ] || [ "$data/tunnel/generator.txt" -nt "$vocab" ] \
  || [ "$data/courtyard/generator.txt" -nt "$vocab" ]; then
  "$expo" vo vocabulary --seq "$data/corridor" --seq "$data/tunnel" --seq "$data/courtyard" \
    --seq "$root/../shared/data/borealhdr_sample" --out "$vocab"
fi
# The short table: one world of each row (seed 11, dev: docs/seeds.md), 256x192, one ORB-SLAM3
# run a cell, the baselines that lead somewhere in the paper table, the shipped agents and two
# exposures held far off. One world and one run decide nothing (docs/judge.md, "Worlds"): it
# shows what a table is; scripts/paper_table.sh gives the verdict (docs/results.md).
short="${EXPO_SHORT_DATA:-$root/data/short-256x192}"
for scene in switch corridor parking; do
  "$expo" dataset generate --if-stale --scene "$scene" --brackets "$brackets" --seed 11 --out "$short/$scene-s11"
done
methods="builtin,zhang24,kim"
for agent in drl-stat drl-feat bc-zhang24; do methods="$methods,policy:$root/models/$agent.safetensors"; done
methods="$methods,fixed:1000,fixed:20000"
"$expo" eval table --seq "$short/switch-s11" --speeds 1 --controllers "$methods" --repeats 1 \
  --vocab "$vocab" --out "$out/short-table-x1" >/dev/null
"$expo" eval table --seq "$short/corridor-s11" --seq "$short/parking-s11" --speeds 2 --controllers "$methods" --repeats 1 \
  --vocab "$vocab" --out "$out/short-table-x2" >/dev/null
echo "demo: datasets in $data and $short, contact sheets and figures in $out:"
ls -1 "$out"/*.png "$out"/*.json "$out"/compare-switch/summary.md "$out"/train/policy.safetensors "$out"/train/training.png
cat "$out"/compare-switch/summary.md
echo
echo "The SHORT table (one world a row, one run a cell: it shows a table, it decides nothing; the"
echo "verdict is scripts/paper_table.sh's, docs/results.md). models/*.md say how each agent was trained."
cat "$out"/short-table-x1/table.md
cat "$out"/short-table-x2/table.md
echo "demo: $(( ($(date +%s) - demo_started + 30) / 60 )) min"

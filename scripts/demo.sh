#!/usr/bin/env bash
# The main job: set-up, build, generate the embedded synthetic dataset (four scenes) if missing,
# render contact sheets, train a small policy with a learner and two actors over Zenoh, and
# compare it with the baselines on a scene it never saw. Outputs land in out/demo/.
set -euo pipefail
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
"$expo" train --launch "$out/demo-launch.toml" --out "$out/train" --budget-minutes 10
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
"$expo" bench --json > "$out/bench.json"
# The paper's table with the agents shipped in models/ (trained by scripts/train_agents.sh) and
# every baseline, judged by ORB-SLAM3 (3 runs a cell, the median shown) at the paper's size,
# 512x384: the held-out switch scene and tunnel at x1, and courtyard, corridor and parking at x1
# and x2, in versions the agents never saw (seed 2; the shipped ones trained on seed 1 of
# corridor, tunnel and courtyard at 256x192, and never saw a car park or the switch). Tunnel is judged at x1 only: at x2 every
# controller lost the portal (101 of 150 frames tracked at best, a held 150 ms as many). One
# ORB-SLAM3 run at a time, with the machine to itself (its verdict depends on the CPU it gets;
# README, "Pace" and "CPU"): both tables took 34 minutes on 2 cores (2026-12-22, eleven columns).
heldout="${EXPO_HELDOUT:-$root/data/heldout-512x384}"
for scene in switch tunnel corridor courtyard parking; do
  seed=2
  [ "$scene" = switch ] && seed=1 # switch is held out whole: its seed-1 version
  "$expo" dataset generate --if-stale --scene "$scene" --brackets "$brackets" --seed "$seed" --size 512x384 \
    --out "$heldout/$scene"
done
methods="builtin,shim,zhang,kim,zhang24"
# The three SAC agents (the paper's rows) and the two policies that copy a classical controller
# from single frames (expo imitate; their own columns, not the paper's).
for agent in drl-stat drl-feat drl-pose bc-zhang24 bc-kim; do methods="$methods,policy:$root/models/$agent.safetensors"; done
# And one exposure held all the way: 5 ms, the best single exposure found by trial on an older
# held-out parking x2 (so an oracle's choice, not a controller; on today's parking no held
# exposure of 5 to 40 ms reaches a row's leading group, on today's corridor 5 ms ties at x2).
# A row it ties is a row exposure control does not decide (README, "The table").
methods="$methods,fixed:5000"
"$expo" eval table --seq "$heldout/switch" --seq "$heldout/tunnel" --speeds 1 --size 512x384 --controllers "$methods" \
  --judge orbslam3 --vocab "$vocab" --out "$out/table-x1" >/dev/null
"$expo" eval table --seq "$heldout/courtyard" --seq "$heldout/corridor" --seq "$heldout/parking" --speeds 1,2 \
  --size 512x384 --controllers "$methods" --judge orbslam3 --vocab "$vocab" --out "$out/table-heldout" >/dev/null
echo "demo: datasets in $data and $heldout, contact sheets and figures in $out:"
ls -1 "$out"/*.png "$out"/*.json "$out"/compare-switch/summary.md "$out"/train/policy.safetensors "$out"/train/training.png
cat "$out"/compare-switch/summary.md
echo
echo "The paper's table (models/*.md say how each agent was trained; reaction times in table.json and reaction.png):"
cat "$out"/table-x1/table.md
cat "$out"/table-heldout/table.md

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
for scene in corridor tunnel switch courtyard; do
  if [ ! -f "$data/$scene/cam0.txt" ]; then
    "$expo" dataset generate --scene "$scene" --brackets "$brackets" --seed 1 --out "$data/$scene"
  fi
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
"$expo" bench --json > "$out/bench.json"
echo "demo: datasets in $data, contact sheets and figures in $out:"
ls -1 "$out"/*.png "$out"/*.json "$out"/compare-switch/summary.md "$out"/train/policy.safetensors "$out"/train/training.png
cat "$out"/compare-switch/summary.md

#!/usr/bin/env bash
# The main job: set-up, build, generate the embedded synthetic dataset (four scenes) if missing,
# and render contact sheets a person can look at. Outputs land in out/demo/.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
cd "$root"
cargo build --release -p launch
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
# A small policy trained on two scenes (about 40 s), then compared on a scene it never saw.
"$expo" train --local --seq "$data/corridor" --seq "$data/courtyard" --input 42 --channels 16,32,32 --hidden 64 \
  --batch 64 --lr 1e-3 --warmup 1000 --updates 1500 --episode-len 100 --replay-capacity 20000 --seed 1 --out "$out/train-small"
"$expo" eval compare --seq "$data/switch" --reward feat --out "$out/compare-switch" \
  --controllers "builtin,shim,zhang,fixed:3000,policy:$out/train-small/policy.safetensors"
"$expo" bench --json > "$out/bench.json"
echo "demo: datasets in $data, contact sheets and figures in $out:"
ls -1 "$out"/*.png "$out"/*.json "$out"/compare-switch/summary.md "$out"/train-small/policy.safetensors
cat "$out"/compare-switch/summary.md

#!/usr/bin/env bash
# Trains the three shipped agents (DRL-stat, DRL-feat, DRL-pose) one after another with the
# distributed trainer (a learner and two actors over Zenoh each), from configs/train/*.toml:
# 15 000 updates or 25 minutes each, whichever comes first, on this 2-core machine. The policies
# and their curves land in models/ (models/<agent>.safetensors, models/<agent>-training.png,
# models/<agent>-returns.csv); the model cards (models/<agent>.md) are written from these.
# `bc-zhang24` and `bc-kim` are not SAC agents: `expo imitate` copies the classical controller
# into the same network from single frames (behaviour cloning; about 15 minutes each).
# The levers (models/drl-bc.md, drl-track.md, drl-pose-worlds.md, drl-pose-links.md,
# drl-pose-links2.md, drl-pose-warm.md, drl-pose-s2.md): stat-bc, feat-bc, pose-bc, track,
# pose-links, pose-links2, pose-warm (after pose: it starts from models/drl-pose.safetensors),
# pose-s2 and pose-s3 (DRL-pose with training seeds 2 and 3), stat-bc-s2, stat-bc-s3,
# pose-links-s2, pose-links-s3, pose-links-s4 (those levers with seeds 2-4: models/levers-over-seeds.md),
# pose-links-s5 (the way back's fifth seed: configured, not yet trained), pose-links-bc,
# pose-links-bc-s2, pose-links-bc-s3 (the way back warm-started from BC-Zhang24), pose-links-kim,
# pose-links-kim-s2, pose-links-kim-s3 (from BC-Kim; both in models/levers-combined.md),
# pose-worlds (its sixteen worlds made first: seeds 5-7 of four families, docs/seeds.md).
# The paper's network (models/drl-pose-paper.md) trains past the 25-minute cap: its config says how.
# Usage: scripts/train_agents.sh [stat|feat|pose|track|pose-links|pose-worlds|stat-bc|...|bc-zhang24|bc-kim ...]
#   (default: the three SAC agents)
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
expo="${EXPO_BIN:-$root/target/release/expo}"
[ -x "$expo" ] || { echo "train_agents: $expo not built (cargo build --release --workspace --bins)" >&2; exit 1; }
for scene in corridor tunnel courtyard; do
  "$expo" dataset generate --if-stale --scene "$scene" --brackets 300 --seed 1 --out "data/synthetic/$scene"
done
[ -f ../shared/data/borealhdr_sample/cam0.txt ] || { echo "train_agents: ../shared/data/borealhdr_sample missing" >&2; exit 1; }
mkdir -p models out/agents
for reward in "${@:-stat feat pose}"; do
  for r in $reward; do
    if [[ "$r" == bc-* ]]; then
      out="out/agents/$r"
      rm -rf "$out"
      "$expo" imitate --teacher "${r#bc-}" --seq data/synthetic/corridor --seq data/synthetic/tunnel \
        --seq data/synthetic/courtyard --seq ../shared/data/borealhdr_sample --samples 40000 --steps 10000 \
        --seed 1 --out "$out"
      cp "$out/policy.safetensors" "models/$r.safetensors"
      cp "$out/training.png" "models/$r-training.png"
      cp "$out/losses.csv" "models/$r-losses.csv"
      cp "$out/imitate.json" "models/$r-imitate.json"
      "$expo" policy inspect "models/$r.safetensors"
      continue
    fi
    if [[ "$r" == *-worlds ]]; then
      "$expo" dataset generate --if-stale --scene parking --brackets 300 --seed 1 --out data/synthetic/parking
      for scene in corridor tunnel courtyard parking; do
        for seed in 5 6 7; do
          "$expo" dataset generate --if-stale --scene "$scene" --brackets 300 --seed "$seed" --out "data/worlds/$scene-s$seed"
        done
      done
    fi
    out="out/agents/drl-$r"
    rm -rf "$out"
    "$expo" train --launch "configs/train/drl-$r.toml" --out "$out" --budget-minutes 25
    cp "$out/policy.safetensors" "models/drl-$r.safetensors"
    cp "$out/training.png" "models/drl-$r-training.png"
    cp "$out/returns.csv" "models/drl-$r-returns.csv"
    "$expo" policy inspect "models/drl-$r.safetensors"
  done
done

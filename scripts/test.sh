#!/usr/bin/env bash
# Runs every test: set-up first (idempotent), then the whole workspace in the one release profile
# the demo uses too, so nothing builds twice.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
cd "$root"
cargo test --release --workspace "$@"

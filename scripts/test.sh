#!/usr/bin/env bash
# Runs every test: set-up first (idempotent), then the whole workspace in the release profile,
# the demo's build (overflow checks and debug assertions on in our crates; Cargo.toml), so
# after scripts/demo.sh only the test harnesses are left to compile.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
cd "$root"
# The distributed tests start the node binaries as real processes: build them first (same
# profile, so the test build reuses everything).
cargo build --release --workspace --bins
cargo test --release --workspace "$@"

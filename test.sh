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
# The policy runtime builds without the checks in release (its kernels are the control step;
# Cargo.toml): its own tests run again with both on. Only that crate recompiles, as a second
# copy beside the release one, which the binaries keep using.
if [ "$#" -eq 0 ]; then
  CARGO_PROFILE_RELEASE_PACKAGE_POLICY_DEBUG_ASSERTIONS=true CARGO_PROFILE_RELEASE_PACKAGE_POLICY_OVERFLOW_CHECKS=true \
    cargo test --release -p policy --lib
fi

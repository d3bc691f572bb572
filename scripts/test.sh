#!/usr/bin/env bash
# Runs every test: set-up first (idempotent), then the whole workspace in the release profile,
# the demo's build (overflow checks on in our crates; Cargo.toml), so after scripts/demo.sh
# only the test harnesses are left to compile.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
cd "$root"
# The distributed tests start the node binaries as real processes: build them first (same
# profile, so the test build reuses everything).
cargo build --release --workspace --bins
if [ "$#" -eq 0 ]; then
  cargo test --release --workspace --exclude tests
  cargo test --release -p tests --test tests -- --skip judge::
  # The paper's judge (ORB-SLAM3, multi-threaded) on a machine of its own: its verdicts depend
  # on the CPU its runs get (ARCHITECTURE, Invariants: "its runs are never starved"), and beside
  # the rest of the suite on 2 cores an agent that tracks alone lost the corridor (66 of 150
  # frames, 2026-12-24).
  cargo test --release -p tests --test tests -- judge:: --test-threads 1
else
  cargo test --release --workspace "$@"
fi
# The policy runtime builds without overflow checks in release (its kernels are the control
# step; Cargo.toml): its own tests run again with them and with debug assertions (the standard
# library's checks of its SIMD kernels' unchecked loads and pointer offsets). It and the two
# crates under it compile a second time (2 minutes, once), beside the release copies the
# binaries keep using.
if [ "$#" -eq 0 ]; then
  CARGO_PROFILE_RELEASE_PACKAGE_POLICY_DEBUG_ASSERTIONS=true CARGO_PROFILE_RELEASE_PACKAGE_POLICY_OVERFLOW_CHECKS=true \
    cargo test --release -p policy --lib
fi

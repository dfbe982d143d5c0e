#!/usr/bin/env bash
# Every test of the workspace, from a fresh checkout: format, lints, unit, property and
# end-to-end tests. Installs nothing beyond the Rust toolchain yet (no models or services are
# needed so far). CI (.ci/run) calls exactly this.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo fmt --all -- --check
cargo clippy --workspace --all-targets --locked -- -D warnings
if cargo nextest --version >/dev/null 2>&1; then
    cargo nextest run --workspace --locked --no-fail-fast
else
    cargo test --workspace --locked --no-fail-fast
fi

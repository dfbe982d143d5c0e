#!/usr/bin/env bash
# Every test of the workspace, from a fresh checkout: format, lints, unit, property and
# end-to-end tests (daemons over zenoh on loopback). Installs what the tests need beyond the
# Rust toolchain: promtool (Debian's `prometheus` package) for the metrics-page test.
# CI (.ci/run) calls exactly this.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v promtool >/dev/null 2>&1; then
    echo "installing promtool (Debian package prometheus)" >&2
    sudo_=""
    if [ "$(id -u)" -ne 0 ]; then sudo_="sudo"; fi
    $sudo_ env DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends prometheus >/dev/null \
        || { $sudo_ apt-get update >/dev/null && $sudo_ env DEBIAN_FRONTEND=noninteractive \
             apt-get install -y --no-install-recommends prometheus >/dev/null; }
fi
promtool --version | head -1

cargo fmt --all -- --check
cargo clippy --workspace --all-targets --locked -- -D warnings
# The end-to-end tests start the daemon program: build every binary first (nextest and
# cargo test both do for the workspace, this makes it explicit).
cargo build --workspace --bins --locked
if cargo nextest --version >/dev/null 2>&1; then
    cargo nextest run --workspace --locked --no-fail-fast
else
    cargo test --workspace --locked --no-fail-fast
fi

#!/usr/bin/env bash
# The test command (README): every test of the workspace. Needs only the Rust toolchain and a C
# compiler (erfars builds ERFA from source as the independent reference for the astrometry).
# Later issues that need servers (Redis, Chromium) install and start them here.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo test --workspace --all-targets
cargo test --workspace --doc

#!/usr/bin/env bash
# Coverage-guided fuzzing of every ag-fuzz target with libFuzzer (cargo fuzz), SECONDS each
# (default 60); what libFuzzer keeps goes into fuzz/corpus/TARGET, which the test command replays.
# Needs cargo-fuzz (`cargo install cargo-fuzz`); the stable toolchain is told to accept the
# nightly-only flags cargo fuzz passes (RUSTC_BOOTSTRAP=1). No sanitizer: Rust is memory-safe
# here, and what is looked for is panics, hangs and runaway memory. A crash is written to
# fuzz/artifacts/TARGET/ and named in the output; the run goes on to the next target.
#
#   scripts/fuzz.sh [SECONDS] [TARGET...]
#   then: cargo fuzz cmin --sanitizer none TARGET fuzz/corpus/TARGET   (to keep the corpus small)
set -euo pipefail
cd "$(dirname "$0")/.."
seconds=${1:-60}
shift || true
targets=("$@")
if [ ${#targets[@]} -eq 0 ]; then
    targets=(fits gaia_csv telemetry_csv fibres_csv tcs_line guide_packets api_json phd2_line)
fi
export RUSTC_BOOTSTRAP=1
# Build once, loudly: a build error must not pass for a quiet run.
cargo fuzz build --sanitizer none
for t in "${targets[@]}"; do
    echo "== $t: ${seconds} s"
    cargo fuzz run --sanitizer none "$t" "fuzz/corpus/$t" -- \
        -max_total_time="$seconds" -max_len=65536 -timeout=10 -rss_limit_mb=2048 -print_final_stats=1 2>&1 \
        | grep -E '^(stat::|==|.*(panicked|crash-|timeout-|oom-|leak-))' || true
done

#!/usr/bin/env bash
# The test command (README): every test of the workspace. Needs only the Rust toolchain and a C
# compiler (erfars builds ERFA from source as the independent reference for the astrometry).
# Servers and programs the tests need are installed here when missing (Redis, Chromium, Firefox, INDI)
# and started by the tests themselves on free loopback ports in temporary directories. Ends with one
# summary line, "tests: N passed, M failed".
#
# There is no doc-test pass: it compiled the workspace a second time (about 4 of the 7 minutes
# on a fresh clone on 2 cores) for one example, which is now tests/doc_example.rs in
# ag-astrometry; examples in docs are marked `ignore` or `text` and live as tests.
set -euo pipefail
cd "$(dirname "$0")/.."
# The noticeboard tests run a real Redis (Debian's redis-server, checked with redis-cli). Install
# it when missing; a test whose server cannot start then fails, it never skips.
if ! command -v redis-server >/dev/null 2>&1 || ! command -v redis-cli >/dev/null 2>&1; then
    echo "installing Debian's redis-server for the noticeboard tests"
    sudo=""
    if [ "$(id -u)" != 0 ]; then sudo="sudo"; fi
    export DEBIAN_FRONTEND=noninteractive
    $sudo apt-get install -y redis-server >/dev/null 2>&1 || { $sudo apt-get update >/dev/null && $sudo apt-get install -y redis-server >/dev/null; }
fi
# The display's tests drive Debian's Chromium (headless, off the network) over the DevTools
# protocol. Installed when missing, as Redis is.
if [ ! -x /usr/bin/chromium ]; then
    echo "installing Debian's chromium for the display tests"
    sudo=""
    if [ "$(id -u)" != 0 ]; then sudo="sudo"; fi
    export DEBIAN_FRONTEND=noninteractive
    $sudo apt-get install -y --no-install-recommends chromium >/dev/null 2>&1 || { $sudo apt-get update >/dev/null && $sudo apt-get install -y --no-install-recommends chromium >/dev/null; }
fi
# and the same page is checked in Firefox (Debian's ESR, over Marionette).
if [ ! -x /usr/bin/firefox-esr ]; then
    echo "installing Debian's firefox-esr for the display tests"
    sudo=""
    if [ "$(id -u)" != 0 ]; then sudo="sudo"; fi
    export DEBIAN_FRONTEND=noninteractive
    $sudo apt-get install -y --no-install-recommends firefox-esr >/dev/null 2>&1 || { $sudo apt-get update >/dev/null && $sudo apt-get install -y --no-install-recommends firefox-esr >/dev/null; }
fi
# The INDI tests run Debian's indiserver with INDI's own simulator drivers (indi-bin 1.9.9).
if ! command -v indiserver >/dev/null 2>&1 || ! command -v indi_simulator_ccd >/dev/null 2>&1; then
    echo "installing Debian's indi-bin for the INDI tests"
    sudo=""
    if [ "$(id -u)" != 0 ]; then sudo="sudo"; fi
    export DEBIAN_FRONTEND=noninteractive
    $sudo apt-get install -y --no-install-recommends indi-bin >/dev/null 2>&1 || { $sudo apt-get update >/dev/null && $sudo apt-get install -y --no-install-recommends indi-bin >/dev/null; }
fi
# Every scratch file of the tests (their directories, Redis and INDI state, Chromium's profiles
# and shared-memory files) goes under one directory of this run, removed afterwards unless a test
# failed: left behind, fifty runs once filled the disk a CI run then needed.
scratch=$(mktemp -d "${TMPDIR:-/tmp}/weave-ag-tests.XXXXXX")
log="$scratch/test.log"
status=0
TMPDIR="$scratch" cargo test --workspace --all-targets 2>&1 | tee "$log" || status=$?
passed=$(grep -E '^test result:' "$log" | sed -E 's/.* ([0-9]+) passed.*/\1/' | awk '{s+=$1} END {print s+0}')
failed=$(grep -E '^test result:' "$log" | sed -E 's/.* ([0-9]+) failed.*/\1/' | awk '{s+=$1} END {print s+0}')
echo "tests: ${passed} passed, ${failed} failed"
if [ "$status" = 0 ]; then
    rm -rf "$scratch"
else
    echo "scratch files of the failed run kept in $scratch"
fi
exit "$status"

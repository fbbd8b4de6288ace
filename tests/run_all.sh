#!/usr/bin/env bash
# Every test: the Rust workspace (unit, integration, end-to-end against real usmd
# processes), then the Python tests (standard MCAP readers) in a venv made under target/.
set -euo pipefail
cd "$(dirname "$0")/.."

# Also builds the binaries the Python tests run (usmd, usm) for the packages' own tests, with
# the same features (a separate `cargo build -p` would compile zenoh again).
cargo test --workspace --locked

venv=target/test-venv
if [ ! -x "$venv/bin/python" ]; then
    python3 -m venv "$venv"
fi
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r tests/python/requirements.txt ./python-client
USMD_BIN="$PWD/target/debug/usmd" "$venv/bin/python" -m pytest -q tests/python

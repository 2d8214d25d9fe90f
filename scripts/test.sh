#!/usr/bin/env bash
# The project's test command (README, CI): installs the Python tools the tests call, builds
# every binary (integration tests start the real processes) and runs every test.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install --quiet --disable-pip-version-check -r scripts/requirements-ci.txt
cargo build --workspace --bins
cargo test --workspace

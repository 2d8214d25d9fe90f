#!/usr/bin/env bash
# Regenerates the golden fixture of tests/regression.rs: a 3-frame lockstep run of the full
# default graph (player -> detector -> frontend -> mapper -> recorder; the recorder without the
# Foxglove image channels, to keep it small) on `nfslam sim --preset small --seed 7`, plus the
# sim's instance masks the detector replays from.
#
# Every change that alters a service's output bytes (an algorithm, a message schema) makes
# tests/regression.rs fail until the fixture is regenerated: run this script, check with
# `cargo test -p nfslam-tests --test regression` that the new fixture replays, and say in the
# commit that (and why) the recorded outputs changed.
#
# Usage: scripts/regen-fixture.sh [--release]   (builds the binaries first)
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
profile=debug
if [ "${1:-}" = "--release" ]; then profile=release; fi
cd "$here"
if [ "$profile" = release ]; then cargo build --release --bins; else cargo build --bins; fi
nfslam="$here/target/$profile/nfslam"
name=sim-small-seed7-3frames
out="$here/recordings/$name"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
cd "$work"
"$nfslam" sim --preset small --seed 7 --frames 3 --out sim
# The default graph, the recorder without Foxglove images.
python3 - "$here/deploy/default.toml" graph.toml <<'PY'
import re, sys
text = open(sys.argv[1]).read()
pat = re.compile(r'(\[\[service\]\]\nname = "recorder"\nrestart = "[^"]*"\n)')
assert pat.search(text), "deploy/default.toml changed: update scripts/regen-fixture.sh"
text = pat.sub(lambda m: m.group(1) + 'args = ["--no-foxglove-images"]\n', text, count=1)
open(sys.argv[2], "w").write(text)
PY
# Relative paths only: the recording's metadata names its source.
"$nfslam" run --config graph.toml --source kitti --source-path sim --frames 3 --rate lockstep \
  --out-dir runs --json > run.json
python3 - run.json <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
assert r["ok"] and r["frames_published"] == 3 and not any(r["restarts"].values()), r
PY
rm -rf "$out" "$here/recordings/$name.mcap"
mkdir -p "$out/instance_0"
cp runs/default/run.mcap "$here/recordings/$name.mcap"
cp sim/instance_0/*.png "$out/instance_0/"
"$nfslam" inspect "$here/recordings/$name.mcap"
du -sh "$here/recordings"

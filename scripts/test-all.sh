#!/usr/bin/env bash
# Every test of the project, Rust and Python, on a fresh machine: makes a venv
# (.venv, or $PFMARL_VENV), installs the Python module from ./python with its test
# dependencies (pytest, lbforaging==2.0.0, rware==2.0.0, ray), runs pytest, then
# `cargo test --release`. Needs cargo, python3 >= 3.9 and the package registries.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=${PFMARL_VENV:-.venv}
start=$(date +%s)
step() { echo; echo "== $* ($(( $(date +%s) - start ))s)"; }

step "python venv ($venv) and the module's install"
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
"$venv/bin/python" -m pip install -q --disable-pip-version-check './python[test]'

step "pytest python/tests"
# From inside python/ the source folder would shadow the installed module; run
# the installed one, from the tests' folder.
(cd python/tests && "../../$venv/bin/python" -m pytest -q -p no:cacheprovider --rootdir=.. .)

step "cargo test --release"
cargo test --release

echo
echo "test-all: every test passed in $(( $(date +%s) - start ))s"

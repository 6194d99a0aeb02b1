#!/usr/bin/env bash
# Tests of the YZNet training tool (PyTorch, kept out of .ci/run): creates a venv under
# target/train-venv, pip-installs requirements.txt (once per change of it), builds
# target/release/rpeod for the export parity test (skip with RPEOD_BIN=path), runs pytest.
# Extra arguments go to pytest (e.g. -k export).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
repo=$(cd "$here/../.." && pwd)
venv=${TRAIN_VENV:-$repo/target/train-venv}
[ -x "$venv/bin/python" ] || python3 -m venv "$venv"
stamp="$venv/.requirements"
if ! cmp -s "$here/requirements.txt" "$stamp"; then
    "$venv/bin/pip" install -q --upgrade pip
    "$venv/bin/pip" install -q -r "$here/requirements.txt"
    cp "$here/requirements.txt" "$stamp"
fi
if [ -z "${RPEOD_BIN:-}" ]; then
    (cd "$repo" && cargo build --release --bin rpeod)
fi
cd "$here"
exec "$venv/bin/python" -m pytest -q tests "$@"

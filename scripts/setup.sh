#!/usr/bin/env bash
# Create .venv and install avsi-gym into it, editable, with the test extras.
# Idempotent: reruns reuse the venv and skip pip when pyproject.toml and
# constraints.txt are unchanged since the last successful install (FORCE=1 reinstalls).
set -euo pipefail
cd "$(dirname "$0")/.."

# python3.11 where it exists: the torch wheel on disk is built for CPython 3.11.
PYTHON="${PYTHON:-$(command -v python3.11 || command -v python3)}"
VENV=.venv
STAMP="$VENV/.avsi-setup-stamp"

if [[ ! -x "$VENV/bin/python" ]]; then
    "$PYTHON" -m venv "$VENV"
fi

want="$(cat pyproject.toml constraints.txt | sha256sum | cut -d' ' -f1)"
if [[ "${FORCE:-0}" != 1 && -f "$STAMP" && "$(cat "$STAMP")" == "$want" ]]; then
    echo "setup.sh: $VENV is up to date"
    exit 0
fi

"$VENV/bin/python" -m pip install --upgrade pip
"$VENV/bin/python" -m pip install -c constraints.txt -e '.[test]'
echo "$want" > "$STAMP"

#!/usr/bin/env bash
# Create .venv and install avsi-gym into it, editable, with the test, video, ros2 and ray extras
# (video: moviepy, for gymnasium.wrappers.RecordVideo and its test; ros2: Cyclone DDS, for avsi-dvrk --ros 2;
# ray: Ray, for the --backend ray commands and their tests on a local two-node cluster).
# Idempotent: reruns reuse the venv and skip pip when pyproject.toml and
# constraints.txt are unchanged since the last successful install (FORCE=1 reinstalls).
# Then links ROS 1 from Debian into it (scripts/install_ros.sh; itself idempotent).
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
else
    # Hide Debian's dist-packages (ROS, linked below) from pip while it resolves,
    # so that every dependency is installed into the venv itself.
    SITE="$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
    rm -f "$SITE/avsi-ros1-debian.pth"
    "$VENV/bin/python" -m pip install --upgrade pip
    "$VENV/bin/python" -m pip install -c constraints.txt -e '.[test,video,ros2,ray]'
    echo "$want" > "$STAMP"
fi

# ROS 1 from Debian for avsi_gym.dvrk and its tests (skips with a message where it cannot).
bash scripts/install_ros.sh "$VENV"

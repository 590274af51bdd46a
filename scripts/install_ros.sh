#!/usr/bin/env bash
# Install ROS 1 (rospy, rosmaster, genpy, the message packages) from Debian and
# make a virtual environment import it, for avsi_gym.dvrk and its tests.
#
#   bash scripts/install_ros.sh [VENV]     # VENV defaults to .venv
#
# Why Debian: ROS 1 is not on PyPI; Debian bookworm packages it. Its modules land
# in /usr/lib/python3/dist-packages, which a venv does not see, so a .pth file
# naming that folder goes into the venv's site-packages. A .pth entry is appended
# to sys.path after site-packages, so the venv's own numpy, yaml, ... still win.
#
# Idempotent: packages already installed are not fetched again (no apt-get update
# then), and the .pth file is rewritten with the same line. Skips with a message
# and exit 0 where it cannot install (not root, not Debian, no apt-get): the
# ROS tests then fail, saying that rospy cannot be imported and how to install it.
set -euo pipefail
cd "$(dirname "$0")/.."

VENV="${1:-.venv}"
# libusb: pyrealsense2's wheel links against it (the RealSense camera backend and its test).
PACKAGES=(python3-rospy python3-rosmaster python3-genpy python3-geometry-msgs python3-sensor-msgs python3-std-msgs libusb-1.0-0)
DIST=/usr/lib/python3/dist-packages
PTH_NAME=avsi-ros1-debian.pth

missing() {
    local pkg
    for pkg in "${PACKAGES[@]}"; do
        dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || echo "$pkg"
    done
}

install_packages() {
    if [[ ! -r /etc/debian_version ]] || ! command -v apt-get >/dev/null || ! command -v dpkg-query >/dev/null; then
        echo "install_ros.sh: not a Debian system (no apt-get/dpkg); skipping the ROS 1 install"
        return 1
    fi
    local todo
    todo="$(missing)"
    if [[ -z "$todo" ]]; then
        echo "install_ros.sh: ROS 1 packages already installed"
        return 0
    fi
    if [[ "$(id -u)" != 0 ]]; then
        echo "install_ros.sh: not root; skipping the ROS 1 install (as root: apt-get install -y" $todo")"
        return 1
    fi
    echo "install_ros.sh: installing" $todo
    apt-get update -qq
    # shellcheck disable=SC2086  # one word per package
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $todo >/dev/null
}

link_venv() {
    if [[ ! -x "$VENV/bin/python" ]]; then
        echo "install_ros.sh: no venv at $VENV; not linking ROS into it"
        return 0
    fi
    local site
    site="$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')"
    echo "$DIST" > "$site/$PTH_NAME"
    if "$VENV/bin/python" -c 'import rospy, rosmaster, genpy, geometry_msgs.msg, sensor_msgs.msg' 2>/dev/null; then
        echo "install_ros.sh: $VENV imports rospy ($site/$PTH_NAME)"
    else
        echo "install_ros.sh: WARNING: $VENV still cannot import rospy after writing $site/$PTH_NAME" >&2
    fi
}

if install_packages; then
    link_venv
fi

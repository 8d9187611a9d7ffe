#!/usr/bin/env bash
# Install what the project needs on a Debian machine with Python 3.11: the system library that
# Open3D loads (libusb-1.0-0), a virtual environment and the Python packages. Safe to rerun.
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${VENV:-.venv}"

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    echo "installing libusb-1.0-0 (Open3D needs it)"
    sudo_cmd=""
    [ "$(id -u)" -eq 0 ] || sudo_cmd="sudo"
    $sudo_cmd apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq libusb-1.0-0 libgomp1
fi

stamp="$venv/.installed"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
    "$venv/bin/pip" install -q --upgrade pip
    "$venv/bin/pip" install -q -e '.[test]'
    touch "$stamp"
fi

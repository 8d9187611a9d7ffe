#!/usr/bin/env bash
# Install what the project needs on a Debian machine with Python 3.11: the system library that
# Open3D loads (libusb-1.0-0), the report's 3D viewer (built with npm), a virtual environment and
# the Python packages; Chromium too with WITH_BROWSER=1 (the tests). Safe to rerun.
set -euo pipefail
cd "$(dirname "$0")/.."
venv="${VENV:-.venv}"

sudo_cmd=""
[ "$(id -u)" -eq 0 ] || sudo_cmd="sudo"
apt_install() {
    $sudo_cmd apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo_cmd apt-get install -y -qq "$@"
}
if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    echo "installing libusb-1.0-0 (Open3D needs it)"
    apt_install libusb-1.0-0 libgomp1
fi
# Chromium only where the browser tests run (make test sets WITH_BROWSER=1); they skip without it
if [ "${WITH_BROWSER:-0}" = 1 ] && ! command -v chromium >/dev/null; then
    echo "installing chromium (the report's browser tests need it)"
    apt_install chromium || echo "could not install chromium: the browser tests will be skipped"
fi
# report.html's 3D viewer: three.js and viewer/src bundled into one script (viewer/dist/viewer.js)
if ! command -v npm >/dev/null; then
    echo "installing nodejs and npm (they build the report's 3D viewer)"
    apt_install nodejs npm || true
fi
bundle=viewer/dist/viewer.js
if command -v npm >/dev/null; then
    if [ ! -f "$bundle" ] || [ -n "$(find viewer/src viewer/package.json viewer/package-lock.json -newer "$bundle")" ]; then
        echo "building the report's 3D viewer (npm)"
        (cd viewer && npm ci --no-audit --no-fund --loglevel=error && npm run --silent build)
    fi
else
    echo "npm not found: report.html will have no 3D viewer (install Node.js and npm, then rerun make setup)"
fi

stamp="$venv/.installed"
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
    [ -x "$venv/bin/python" ] || python3 -m venv "$venv"
    "$venv/bin/pip" install -q --upgrade pip
    "$venv/bin/pip" install -q -e '.[test]'
    touch "$stamp"
fi

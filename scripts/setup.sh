#!/usr/bin/env bash
# Create or reuse the project's virtual environment (.venv) and install what is missing.
#
#   scripts/setup.sh          what the workstation needs
#   scripts/setup.sh --test   the same plus the test tools (pytest, playwright, Debian's chromium)
#
# System packages (the shared libraries open3d-cpu's libOpen3D.so links against; chromium for
# the browser tests) are installed with apt-get only when run as root on Debian; otherwise the
# script says what is missing and goes on (browser tests then skip with that reason).
set -euo pipefail
cd "$(dirname "$0")/.."

want_test=0
[ "${1:-}" = "--test" ] && want_test=1

venv=${VENV:-.venv}
python=${PYTHON:-python3}

# --- system packages -------------------------------------------------------------------------
# open3d-cpu fails to import without any of these: libOpen3D.so needs libEGL.so.1, libGL.so.1,
# libX11.so.6, libudev.so.1, libusb-1.0.so.0 and libidn2.so.0 (readelf -d); a minimal Debian
# lacks libusb-1.0-0, libegl1, libgl1 and libx11-6
apt_pkgs=(libusb-1.0-0 libegl1 libgl1 libx11-6 libudev1 libidn2-0)
[ "$want_test" = 1 ] && apt_pkgs+=(chromium)
missing=()
for pkg in "${apt_pkgs[@]}"; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "ok installed" || missing+=("$pkg")
done
if ! "$python" -m venv --help >/dev/null 2>&1 || ! "$python" -c "import ensurepip" >/dev/null 2>&1; then
    missing+=(python3-venv)
fi
if [ "${#missing[@]}" -gt 0 ]; then
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
        echo "setup: installing Debian packages: ${missing[*]}"
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
    else
        echo "setup: missing Debian packages (run as root to install): ${missing[*]}" >&2
    fi
fi

# --- virtual environment ---------------------------------------------------------------------
if [ ! -x "$venv/bin/python" ]; then
    echo "setup: creating $venv"
    "$python" -m venv "$venv"
fi
extras=""
[ "$want_test" = 1 ] && extras="[test]"
stamp="$venv/.spreg-installed$( [ "$want_test" = 1 ] && echo -test )-$(cat pyproject.toml | sha256sum | cut -c1-16)"
if [ ! -f "$stamp" ]; then
    echo "setup: installing Python packages into $venv (first run takes a few minutes)"
    "$venv/bin/python" -m pip install -q --upgrade pip
    "$venv/bin/python" -m pip install -q -e ".$extras"
    touch "$stamp"
fi

#!/usr/bin/env bash
# Idempotent set-up: Debian's libusb (open3d needs it at run time), a virtual environment in
# .venv and the package with its test extra. Safe to run again; does nothing when all is there.
set -euo pipefail
cd "$(dirname "$0")/.."
have_libusb() {
    # ldconfig lives in /sbin, which a plain user's PATH may lack; the library files are the fallback
    { ldconfig -p || /sbin/ldconfig -p; } 2>/dev/null | grep -q 'libusb-1.0.so.0' \
        || compgen -G '/usr/lib/*/libusb-1.0.so.0' >/dev/null || compgen -G '/lib/*/libusb-1.0.so.0' >/dev/null
}
if ! have_libusb; then
    # a second set-up running beside this one (the two quick-start commands) waits here, then
    # finds the library installed; apt itself also waits for other apt users' locks
    exec 9>"${TMPDIR:-/tmp}/lsq_calib_setup_apt.lock"
    flock 9
    if ! have_libusb; then
        echo "[setup] installing Debian's libusb-1.0-0 (open3d needs it)" >&2
        SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
        $SUDO apt-get -o DPkg::Lock::Timeout=300 update -qq >/dev/null
        DEBIAN_FRONTEND=noninteractive $SUDO apt-get -o DPkg::Lock::Timeout=300 install -y -qq libusb-1.0-0 >/dev/null
    fi
    exec 9>&-
fi
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
    echo "[setup] creating .venv" >&2
    "$PY" -m venv .venv
fi
stamp=.venv/.lsq_calib_installed
# constraints.txt pins the exact versions the suite passed with (scripts/refresh_constraints.sh)
constraints=()
[ -f constraints.txt ] && constraints=(-c constraints.txt)
if [ ! -f "$stamp" ] || [ setup.cfg -nt "$stamp" ] || [ pyproject.toml -nt "$stamp" ] \
        || { [ -f constraints.txt ] && [ constraints.txt -nt "$stamp" ]; }; then
    echo "[setup] installing lsq_calib and its dependencies into .venv" >&2
    .venv/bin/python -m pip install -q --upgrade pip >/dev/null
    .venv/bin/python -m pip install -q "${constraints[@]}" -e ".[test,cholmod]"
    touch "$stamp"
fi

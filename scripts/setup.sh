#!/usr/bin/env bash
# The one set-up path of morphcomp: system libraries, .venv, the patched EvoGym wheel, the package.
# Idempotent: a second run checks and returns in seconds. Every failing step names itself.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
VENV="$ROOT/.venv"
WHEEL_CACHE="$ROOT/.cache/wheels"
STAMP="$VENV/.morphcomp-setup"
PYTHON="${PYTHON:-python3.11}"

step() { echo "==> setup: $*"; }
fail() { echo "setup: error: $*" >&2; exit 1; }

# Everything that decides what gets installed; a change to any of them reruns the install.
fingerprint() {
  cat requirements.lock pyproject.toml scripts/build_evogym.py scripts/setup.sh | sha256sum | cut -d' ' -f1
}

# EvoGym links libGL/libX11 even headless; the -dev packages, cmake and g++ build it;
# Xvfb and xauth give the renderer a virtual display; chromium renders the HTML report headless in its test.
SYSTEM_PACKAGES=(cmake g++ make libgl1 libgl1-mesa-dev libglu1-mesa-dev libx11-dev libxrandr-dev
  libxinerama-dev libxcursor-dev libxi-dev xvfb xauth chromium)

install_system_packages() {
  local missing=()
  for pkg in "${SYSTEM_PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
  done
  [ ${#missing[@]} -eq 0 ] && return 0
  step "installing system packages: ${missing[*]}"
  local sudo=""
  [ "$(id -u)" -eq 0 ] || sudo="sudo"
  command -v apt-get >/dev/null || fail "missing system packages (${missing[*]}) and no apt-get; install them by hand"
  $sudo apt-get update -qq || fail "apt-get update failed"
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}" \
    || fail "apt-get install ${missing[*]} failed"
}

create_venv() {
  if [ -x "$VENV/bin/python" ]; then
    "$VENV/bin/python" -c 'import sys; assert (3, 11, 4) <= sys.version_info[:3] < (3, 12)' \
      || fail ".venv is not Python 3.11.4 or later 3.11; remove it (rm -rf .venv) and run again"
    return 0
  fi
  command -v "$PYTHON" >/dev/null || fail "$PYTHON not found; install Python 3.11 or set PYTHON=/path/to/python3.11"
  # 3.11.4 brought tarfile's extraction filters, which the EvoGym build and the study store use.
  "$PYTHON" -c 'import sys; assert (3, 11, 4) <= sys.version_info[:3] < (3, 12)' \
    || fail "$PYTHON is not Python 3.11.4 or later 3.11; install one or set PYTHON=/path/to/python3.11"
  # A Python built without these (pyenv only warns) breaks the study store and the workers.
  "$PYTHON" -c 'import sqlite3, ctypes, lzma, bz2, ssl' 2>/dev/null \
    || fail "$PYTHON lacks sqlite3, ctypes, lzma, bz2 or ssl; rebuild it with libsqlite3-dev libffi-dev liblzma-dev libbz2-dev libssl-dev installed"
  step "creating .venv with $("$PYTHON" --version)"
  "$PYTHON" -m venv "$VENV" || fail "python -m venv failed"
}

install_python_packages() {
  step "installing pinned dependencies (requirements.lock)"
  "$VENV/bin/python" -m pip install -q --upgrade "pip==26.3" || fail "upgrading pip failed"
  "$VENV/bin/python" -m pip install -q -r requirements.lock || fail "pip install -r requirements.lock failed"
}

install_evogym() {
  local wheel
  wheel="$(ls "$WHEEL_CACHE"/evogym-2.0.0-*.whl 2>/dev/null | head -n1 || true)"
  if [ -z "$wheel" ]; then
    step "building EvoGym 2.0.0 from its sdist (about 2 minutes on 2 cores)"
    # The build's own output goes to stderr, so it shows; stdout is only the wheel's path.
    wheel="$("$VENV/bin/python" scripts/build_evogym.py --out "$WHEEL_CACHE")" \
      || fail "building EvoGym failed (see the output above)"
  fi
  step "installing $(basename "$wheel")"
  "$VENV/bin/python" -m pip install -q --no-deps --force-reinstall "$wheel" || fail "installing $wheel failed"
}

install_package() {
  step "installing morphcomp (editable)"
  "$VENV/bin/python" -m pip install -q --no-deps --no-build-isolation -e . || fail "pip install -e . failed"
}

check_imports() {
  "$VENV/bin/python" -c 'import evogym.envs, morphcomp, numpy; assert int(numpy.__version__.split(".")[0]) >= 2' \
    || fail "the installed environment does not import (evogym.envs, morphcomp, numpy>=2)"
}

install_system_packages
create_venv
# Taken before installing, so that a file edited during the install leaves the stamp stale.
WANTED="$(fingerprint)"
if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$WANTED" ] && check_imports 2>/dev/null; then
  step "up to date"
  exit 0
fi
install_python_packages
install_evogym
install_package
check_imports
echo "$WANTED" > "$STAMP"
step "done: $("$VENV/bin/python" -c 'import numpy, evogym, morphcomp; print(f"morphcomp {morphcomp.__version__}, numpy {numpy.__version__}")')"

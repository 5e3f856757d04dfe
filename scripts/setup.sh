#!/usr/bin/env bash
# Set up everything this project needs on a fresh Debian machine (Python 3.11, no GPU).
# Safe to re-run: each step is skipped when it is already done.
#
#   scripts/setup.sh          what the demo needs
#   scripts/setup.sh --test   also what the tests need
#
# Debian packages (installed only if missing; needs root or sudo):
#   libegl1, libgl1-mesa-dri  - EGL and Mesa's software rasteriser: MuJoCo renders clips
#                               offscreen through them (MUJOCO_GL=egl) on machines with no GPU.
#   nodejs, npm               - install the pages' JavaScript packages (frontend/package.json).
#   with --test: postgresql   - the service tests also run against a real PostgreSQL server;
#                chromium     - the page tests drive it headless through Playwright.
set -euo pipefail
cd "$(dirname "$0")/.."

PYTHON="${PYTHON:-python3}"
VENV="${VENV:-.venv}"
DEBIAN_PACKAGES=(libegl1 libgl1-mesa-dri)
TEST_DEBIAN_PACKAGES=(postgresql chromium)
WITH_TESTS=0
for arg in "$@"; do
    case "$arg" in
        --test) WITH_TESTS=1 ;;
        *) echo "usage: $0 [--test]" >&2; exit 2 ;;
    esac
done

log() { printf '[setup] %s\n' "$*" >&2; }

install_debian_packages() {
    local missing=()
    for pkg in "$@"; do
        dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
    done
    [ ${#missing[@]} -eq 0 ] && return 0
    if ! command -v apt-get >/dev/null; then
        log "please install these packages with your system's package manager: ${missing[*]}"
        return 1
    fi
    local sudo=""
    [ "$(id -u)" -ne 0 ] && sudo="sudo"
    log "installing Debian packages: ${missing[*]}"
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq --no-install-recommends "${missing[@]}"
}

if command -v dpkg-query >/dev/null; then
    wanted=("${DEBIAN_PACKAGES[@]}")
    command -v npm >/dev/null || wanted+=(nodejs npm)
    if [ "$WITH_TESTS" = 1 ]; then wanted+=("${TEST_DEBIAN_PACKAGES[@]}"); fi
    install_debian_packages "${wanted[@]}"
fi

# The pages' JavaScript packages (served by the service itself; no CDN).
if [ -f frontend/package.json ]; then
    if [ ! -d frontend/node_modules ] || [ frontend/package-lock.json -nt frontend/node_modules ]; then
        log "installing the pages' JavaScript packages (npm ci)"
        (cd frontend && npm ci --no-audit --no-fund --loglevel=error)
        touch frontend/node_modules
    fi
fi

"$PYTHON" - <<'PY'
import sys
if sys.version_info < (3, 11):
    sys.exit(f"Python 3.11 or newer is needed, found {sys.version.split()[0]}")
PY

if [ ! -x "$VENV/bin/python" ]; then
    log "creating virtual environment in $VENV"
    "$PYTHON" -m venv "$VENV"
fi

# Re-install only when the dependency list or this script changed.
stamp="$VENV/.ubp2-setup"
want="$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
    log "environment up to date ($VENV)"
    exit 0
fi

pip=("$VENV/bin/python" -m pip --disable-pip-version-check -q)
# The CPU build of PyTorch: on this kind of machine the wheel lies on disk, and pinning it first
# stops pip from pulling the multi-GB CUDA build for the project's torch requirement.
if ! "$VENV/bin/python" -c "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '2.13.0')" 2>/dev/null; then
    log "installing PyTorch 2.13.0 (CPU build)"
    # TORCH_INDEX_URL: where no local CPU wheel is set up (e.g. a Docker build), point this at
    # PyTorch's CPU wheel index.
    "${pip[@]}" install "torch==2.13.0" ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"}
fi
log "installing the project and its test extras"
"${pip[@]}" install -e ".[test]"
echo "$want" > "$stamp"
log "done: $VENV"

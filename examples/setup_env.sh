#!/usr/bin/env bash
# Create (or reuse) the project's virtual environment on a fresh Debian/Ubuntu machine.
#   - finds a Python >= 3.12 (PATH first, then pyenv), says so clearly when there is none;
#   - installs the Debian packages MuJoCo rendering and video decoding need (libosmesa6, ffmpeg);
#   - pip-installs this repo (editable) with the extras given as arguments (default: sim).
# Usage: source examples/setup_env.sh [extras]   (sets VENV and PY; safe to run repeatedly)
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${CAAT_VENV:-$ROOT/.venv}"
EXTRAS="${1:-sim}"

find_python() {
    local candidates=() p
    for p in python3.12 python3.13 python3.14 python3 python; do
        command -v "$p" >/dev/null 2>&1 && candidates+=("$(command -v "$p")")
    done
    if command -v pyenv >/dev/null 2>&1; then
        for p in "$(pyenv root)"/versions/3.1[2-9]*/bin/python3; do [ -x "$p" ] && candidates+=("$p"); done
    fi
    for p in "${candidates[@]}"; do
        if "$p" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' >/dev/null 2>&1; then
            echo "$p"
            return 0
        fi
    done
    return 1
}

install_debian_packages() {
    local missing=() pkg
    for pkg in libosmesa6 ffmpeg; do
        dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
    done
    [ ${#missing[@]} -eq 0 ] && return 0
    if ! command -v apt-get >/dev/null 2>&1; then
        echo "[setup] WARNING: cannot install ${missing[*]} (no apt-get); MuJoCo rendering needs libosmesa6 (CPU) or EGL (GPU)." >&2
        return 0
    fi
    local sudo=""
    [ "$(id -u)" -ne 0 ] && command -v sudo >/dev/null 2>&1 && sudo="sudo"
    echo "[setup] installing Debian packages: ${missing[*]}"
    export DEBIAN_FRONTEND=noninteractive
    $sudo apt-get install -y -q "${missing[@]}" >/dev/null 2>&1 \
        || { $sudo apt-get update -q >/dev/null && $sudo apt-get install -y -q "${missing[@]}" >/dev/null; }
}

install_debian_packages

if [ ! -x "$VENV/bin/python" ]; then
    if ! BASE_PY="$(find_python)"; then
        echo "[setup] ERROR: no Python >= 3.12 found on PATH or under pyenv (lerobot >= 0.6 needs 3.12)." >&2
        echo "[setup]        Install one (e.g. 'pyenv install 3.12') or set CAAT_VENV to an existing 3.12 venv." >&2
        exit 1
    fi
    echo "[setup] creating $VENV with $BASE_PY ($("$BASE_PY" --version))"
    "$BASE_PY" -m venv "$VENV"
fi
PY="$VENV/bin/python"

# torch's CUDA wheels are ~3 GB; one dropped connection must not fail a whole install.
# pip resumes a broken download (PIP_RESUME_RETRIES, pip >= 25.1; older pips ignore the
# variable), and a failed install is retried: wheels already downloaded come from pip's cache.
pip_with_retries() {
    local attempt
    for attempt in 1 2 3; do
        PIP_RESUME_RETRIES="${PIP_RESUME_RETRIES:-20}" "$PY" -m pip install "$@" && return 0
        [ "$attempt" -lt 3 ] && echo "[setup] pip install failed (attempt $attempt of 3); retrying in ${CAAT_PIP_RETRY_DELAY:-30} s" >&2 \
            && sleep "${CAAT_PIP_RETRY_DELAY:-30}"
    done
    echo "[setup] ERROR: pip install $* failed 3 times (see pip's message above)." >&2
    return 1
}

# Re-install only when pyproject.toml or the extras changed.
STAMP="$VENV/.caat-installed"
WANT="$(cat "$ROOT/pyproject.toml" | sha256sum | cut -d' ' -f1) $EXTRAS"
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$WANT" ]; then
    echo "[setup] pip install -e .[$EXTRAS] (first time: torch + lerobot, a few minutes)"
    pip_with_retries -q --upgrade pip >/dev/null
    pip_with_retries -q -e "$ROOT[$EXTRAS]" 2> >(grep -v "WARNING: Location" >&2)
    echo "$WANT" > "$STAMP"
fi

# MuJoCo picks its GL backend at import: osmesa on CPU machines, EGL where an NVIDIA GPU is present.
if [ -z "${MUJOCO_GL:-}" ]; then
    if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then export MUJOCO_GL=egl; else export MUJOCO_GL=osmesa; fi
fi
export PYOPENGL_PLATFORM="${PYOPENGL_PLATFORM:-$MUJOCO_GL}"
export HF_HUB_OFFLINE="${HF_HUB_OFFLINE:-1}"
export PATH="$VENV/bin:$PATH"
echo "[setup] ready: $("$PY" --version), venv $VENV, MUJOCO_GL=$MUJOCO_GL"

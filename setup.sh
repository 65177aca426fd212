#!/usr/bin/env bash
# armloop set-up and entry point for a fresh Debian machine.
#
#   ./setup.sh demo [ARGS...]   install everything, then run `armloop demo ARGS...`
#   ./setup.sh test [ARGS...]   install everything, then lint and run the whole test suite
#   ./setup.sh                  install everything only
#
# Idempotent: Debian packages are installed only when missing, and the virtual
# environment (.venv) is rebuilt only when pyproject.toml or setup.py changes.
set -euo pipefail
cd "$(dirname "$0")"

DEBIAN_PACKAGES=(python3-venv gcc-avr avr-libc simavr libsimavr-dev libelf-dev avrdude arduino-core-avr)
VENV=.venv
PY=${PYTHON:-python3}

say() { printf '\033[1m==> %s\033[0m\n' "$*" >&2; }

install_debian() {
    local missing=()
    for p in "${DEBIAN_PACKAGES[@]}"; do
        dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
    done
    # python3-venv is only needed where the interpreter has no venv module.
    if [ "${#missing[@]}" -gt 0 ] && [ "${missing[0]}" = python3-venv ] && "$PY" -c 'import venv, ensurepip' 2>/dev/null; then
        missing=("${missing[@]:1}")
    fi
    [ "${#missing[@]}" -eq 0 ] && return 0
    say "installing Debian packages: ${missing[*]}"
    local sudo=""
    [ "$(id -u)" -ne 0 ] && sudo=sudo
    $sudo apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "${missing[@]}" >/dev/null
}

install_python() {
    local stamp="$VENV/.armloop-installed"
    local want
    want=$(cat pyproject.toml setup.py | sha256sum | cut -c1-16)
    if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -x "$VENV/bin/armloop" ]; then
        return 0
    fi
    say "creating the virtual environment in $VENV"
    [ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
    "$VENV/bin/python" -m pip install -q --upgrade pip >/dev/null
    "$VENV/bin/python" -m pip install -q -e ".[test]"
    echo "$want" > "$stamp"
}

install_debian
install_python

case "${1:-}" in
    demo) shift; exec "$VENV/bin/armloop" demo "$@" ;;
    test)
        shift
        say "lint (ruff)"
        "$VENV/bin/ruff" check host codegen hil tests setup.py
        say "layer contract (import-linter)"
        "$VENV/bin/lint-imports"
        say "tests (pytest)"
        exec "$VENV/bin/python" -m pytest "$@" ;;
    "") say "ready: $VENV/bin/armloop --help" ;;
    *) echo "usage: ./setup.sh [demo|test] [ARGS...]" >&2; exit 2 ;;
esac

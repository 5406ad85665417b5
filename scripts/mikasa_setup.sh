#!/usr/bin/env bash
# Build the MIKASA-Robo side environment (issue 27): `make mikasa` runs this.
#
#   scripts/mikasa_setup.sh [ENV_DIR]     default $CONTEXTVLA_MIKASA_ENV, else .side/mikasa
#
# 1. Vulkan on the CPU: SAPIEN renders through Vulkan even for state observations. Debian bookworm's
#    Mesa 22.3 lavapipe fails ("Failed to find a supported physical device"); Mesa 25 from
#    bookworm-backports works. Installed with apt (root) when lavapipe is missing; skipped when a
#    lavapipe ICD is already there; without apt it stops with what to install.
# 2. A Python 3.11 venv holding MIKASA's own stack, apart from the project's .venv (their numpy /
#    gymnasium pins conflict with ours): the CPU torch wheel, numpy 1.26.4, mani_skill 3.0.1 (SAPIEN
#    3.0.3: mikasa-robo-suite 1.0.0's own pins, mani_skill 3.0.0b15 / sapien 3.0.0b1, cannot create a
#    Vulkan device on a CPU), gymnasium 0.29.1, then mikasa-robo-suite 1.0.0 without its dependency
#    pins, then what its modules import. Plus the openpi client's wire format (msgpack, websockets)
#    for the benchmark-side client (contextvla/sim/mikasa_client.py).
# Idempotent: a finished environment (the stamp file) is left alone; delete ENV_DIR to rebuild.
set -euo pipefail
cd "$(dirname "$0")/.."
ENV_DIR=${1:-${CONTEXTVLA_MIKASA_ENV:-.side/mikasa}}
PYTHON=${PYTHON:-python3.11}
STAMP="$ENV_DIR/.installed"
ICD_GLOB="/usr/share/vulkan/icd.d/lvp_icd*.json"

have_lavapipe() {
    # a lavapipe ICD from Mesa >= 23 (bookworm's 22.3 fails with SAPIEN)
    ls $ICD_GLOB >/dev/null 2>&1 || return 1
    local v
    v=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || echo "")
    [ -z "$v" ] && return 0   # not a Debian package: trust what is there
    dpkg --compare-versions "$v" ge 23
}

vulkan() {
    if have_lavapipe; then
        echo "mikasa: lavapipe Vulkan driver present ($(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || echo '?'))"
        return 0
    fi
    if ! command -v apt-get >/dev/null 2>&1; then
        echo "mikasa: no apt-get here. SAPIEN needs a Vulkan driver that works on this machine: on Debian bookworm," >&2
        echo "  apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1 (Mesa >= 23, lavapipe)." >&2
        exit 1
    fi
    if [ "$(id -u)" != 0 ]; then
        echo "mikasa: installing the Vulkan driver needs root: run as root, or first:" >&2
        echo "  sudo apt-get install -t bookworm-backports mesa-vulkan-drivers libvulkan1" >&2
        exit 1
    fi
    local codename
    codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
    if [ "$codename" = bookworm ]; then
        if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
            echo "mikasa: adding bookworm-backports to apt's sources (/etc/apt/sources.list.d/contextvla-backports.sources)"
            printf 'Types: deb\nURIs: http://deb.debian.org/debian\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' \
                > /etc/apt/sources.list.d/contextvla-backports.sources
        fi
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1
    else  # a newer Debian / Ubuntu ships Mesa >= 23 in its main suite
        apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq mesa-vulkan-drivers libvulkan1
    fi
    have_lavapipe || { echo "mikasa: apt installed Mesa $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers) but no lavapipe >= 23 ICD in $ICD_GLOB" >&2; exit 1; }
}

venv() {
    if [ -f "$STAMP" ]; then
        echo "mikasa: $ENV_DIR is already built (delete it to rebuild)"
        return 0
    fi
    command -v "$PYTHON" >/dev/null 2>&1 || { echo "mikasa: need $PYTHON on PATH (or PYTHON=...)" >&2; exit 1; }
    test -x "$ENV_DIR/bin/python" || "$PYTHON" -m venv "$ENV_DIR"
    local pip="$ENV_DIR/bin/python -m pip"
    $pip install -q --upgrade pip
    $pip install -q torch==2.13.0
    $pip install -q numpy==1.26.4 mani_skill==3.0.1 "setuptools<81" six gymnasium==0.29.1
    $pip install -q --no-deps mikasa-robo-suite==1.0.0
    $pip install -q "pandas<3" opencv-python==4.10.0.84 colorama rich "tensorboard>=2.15,<2.16" \
        "msgpack>=1.0" "websockets>=13" "typing_extensions" "numpy==1.26.4"
    # the unchanged openpi client the benchmark-side client speaks to `contextvla serve` with
    $pip install -q --no-deps "openpi-client==0.1.2"
    touch "$STAMP"
}

SECONDS=0
vulkan
venv
echo "mikasa: ready in ${SECONDS}s: $ENV_DIR ($(du -sh "$ENV_DIR" | cut -f1)); check: $ENV_DIR/bin/python -c 'import mikasa_robo_suite, mani_skill, sapien'"

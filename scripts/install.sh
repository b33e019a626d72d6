#!/usr/bin/env bash
# Idempotent set-up for a fresh Debian 12/13 machine (root, no GPU):
#   system Vulkan driver (Mesa >= 25 lavapipe, which SAPIEN accepts), Debian's PostgreSQL server
#   (for BACKEND=postgres; the scripts run their own cluster, not the system one), Debian's chromium
#   (the browser test), a venv in .venv, torch==2.13.0 (CPU build) first, then the project and its
#   pinned dependencies.
# Re-running is cheap: each step is skipped when its stamp is newer than its inputs.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
PY=${PYTHON:-python3}

need_sudo() { if [ "$(id -u)" -ne 0 ]; then echo sudo; fi; }

install_vulkan() {
  if [ -f /usr/share/vulkan/icd.d/lvp_icd.json ] && dpkg -s libvulkan1 >/dev/null 2>&1; then
    local mesa
    mesa=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null | cut -d. -f1 | sed 's/^[0-9]*://')
    if [ "${mesa:-0}" -ge 25 ]; then return 0; fi
  fi
  local S; S=$(need_sudo)
  local codename; codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
  echo "[install] Vulkan CPU driver (Mesa lavapipe) for ${codename:-unknown}"
  if [ "$codename" = "bookworm" ]; then
    # Mesa 22 (bookworm default) lacks descriptorBindingPartiallyBound, which SAPIEN needs.
    if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
      local mirror
      mirror=$(grep -rhoE 'https?://[^ ]+/debian/?' /etc/apt/sources.list /etc/apt/sources.list.d/ 2>/dev/null | head -1 || true)
      mirror=${mirror:-http://deb.debian.org/debian}
      if ls /etc/apt/sources.list.d/*.sources >/dev/null 2>&1 && grep -qs "URIs:" /etc/apt/sources.list.d/*.sources; then
        mirror=$(grep -h "URIs:" /etc/apt/sources.list.d/*.sources | head -1 | awk '{print $2}')
      fi
      echo "deb ${mirror%/} bookworm-backports main" | $S tee /etc/apt/sources.list.d/bookworm-backports.list >/dev/null
    fi
    $S apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $S apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
  else
    $S apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $S apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
  fi
}

apt_install() { # apt_install WHAT PACKAGE [apt-get options]: Debian's package, or a warning without apt-get
  local what=$1 pkg=$2; shift 2
  if ! command -v apt-get >/dev/null 2>&1; then
    echo "[install] no $what and no apt-get to install $pkg"
    return 1
  fi
  local S; S=$(need_sudo)
  echo "[install] $what (Debian's $pkg package)"
  $S apt-get update -qq
  $S env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "$@" "$pkg" >/dev/null
}

install_postgres() { # Debian's postgresql (15 on Debian 12, 17 on 13): BACKEND=postgres runs a private cluster
  local f
  for f in /usr/lib/postgresql/*/bin/initdb; do [ -x "$f" ] && return 0; done
  apt_install "PostgreSQL server" postgresql --no-install-recommends \
    || { echo "[install] BACKEND=postgres will not work (BACKEND=sqlite does)"; return 0; }
  for f in /usr/lib/postgresql/*/bin/initdb; do [ -x "$f" ] && return 0; done
  echo "[install] apt-get installed postgresql, but no /usr/lib/postgresql/<version>/bin/initdb appeared" >&2
  return 1
}

install_chromium() { # Debian's chromium: the browser test of the report and the MLflow UI (tests/browser.py)
  command -v chromium >/dev/null 2>&1 && return 0
  apt_install "Chromium (headless)" chromium || echo "[install] the browser test (tests/test_e2e.py) will fail"
}

install_python() {
  local stamp="$VENV/.installed"
  if [ -f "$stamp" ] && [ "$stamp" -nt pyproject.toml ]; then return 0; fi
  [ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
  "$VENV/bin/pip" install -q --upgrade pip
  # torch first and pinned: an open range would pull a multi-GB CUDA build.
  "$VENV/bin/pip" install -q torch==2.13.0
  "$VENV/bin/pip" install -q -e ".[dev]"
  touch "$stamp"
}

install_vulkan
install_postgres
install_chromium
install_python
echo "[install] ready: $VENV"

#!/usr/bin/env bash
# Everything from nothing: Debian packages for headless GL, a virtualenv, torch 2.13.0 (CPU, local disk)
# first, then rephoto itself. Safe to re-run; each step is skipped when already done.
set -euo pipefail
VENV=${VENV:-.venv}
APT_PKGS=(libegl1 libgl1 libegl-mesa0 libgl1-mesa-dri chromium)

missing=()
for p in "${APT_PKGS[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if ((${#missing[@]})); then
  if [ "$(id -u)" = 0 ]; then
    echo "setup: installing Debian packages ${missing[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "setup: missing Debian packages: ${missing[*]} (sudo apt-get install ${missing[*]})" >&2
    exit 1
  fi
fi

# PostgreSQL for `make serve-fleet`: optional, so a machine without it still sets up (its tests then skip).
if ! dpkg -s postgresql >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
  echo "setup: installing Debian's postgresql (for make serve-fleet)"
  { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql; } >/dev/null 2>&1 \
    || echo "setup: postgresql could not be installed: the fleet's PostgreSQL tests will skip" >&2
fi

[ -x "$VENV/bin/python" ] || { echo "setup: creating $VENV"; python3 -m venv "$VENV"; }
# torch first and pinned: a bare requirement could resolve to a multi-GB CUDA build.
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  echo "setup: installing torch==2.13.0"
  "$VENV/bin/pip" install -q torch==2.13.0 2> >(grep -v "is ignored" >&2)
fi
echo "setup: installing rephoto"
"$VENV/bin/pip" install -q -e ".[dev]" 2> >(grep -v "is ignored" >&2)

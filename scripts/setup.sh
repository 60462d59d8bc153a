#!/usr/bin/env bash
# Installs what the cell controller needs on a fresh Debian machine: Graphviz (tree SVG/PNG
# dumps), libusb (pyrealsense2 imports it), Chromium (the operator station's browser test drives
# it through Playwright; Playwright's own browser download is never used), and the package with
# its test extras.
set -euo pipefail
cd "$(dirname "$0")/.."
need=()
for pkg in graphviz libusb-1.0-0 libegl1 libgl1 chromium; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need+=("$pkg")
done
if [ ${#need[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
  else
    echo "setup.sh: please install Debian packages: ${need[*]} (sudo apt-get install ${need[*]})" >&2
  fi
fi
python3 -m pip install -q --disable-pip-version-check -e '.[test]'
# pyenv (as on this project's machines) only sees a newly installed console script after a rehash
if command -v pyenv >/dev/null 2>&1; then pyenv rehash; fi

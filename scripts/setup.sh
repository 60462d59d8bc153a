#!/usr/bin/env bash
# Installs what the cell controller needs on a fresh Debian machine: Graphviz (tree SVG/PNG
# dumps), libusb (pyrealsense2 imports it), Chromium (the operator station's browser test drives
# it through Playwright; Playwright's own browser download is never used), the locked Python
# environment (requirements.lock) and the package itself.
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
# The locked environment (requirements.lock: every distribution at the exact version the results
# were made with; refresh it with `python3 -m cell.app.environment lock`), then the package itself
# without resolving anything more. Each step is skipped when it is already in place.
pip_install() { python3 -m pip install -q --disable-pip-version-check --root-user-action=ignore "$@"; }
installed_matches() {  # $1 = lock: every pin installed at its version (a local label like +cpu aside)?
  python3 -P - "$1" <<'PY'
import importlib.metadata as md, sys
for line in open(sys.argv[1]):
    line = line.split("#", 1)[0].strip()
    if line:
        name, _, version = line.partition("==")
        try:
            if md.version(name).split("+", 1)[0] != version:
                sys.exit(1)
        except md.PackageNotFoundError:
            sys.exit(1)
PY
}
editable_here() {  # is twostage-cell installed editable from this checkout, since pyproject.toml last changed?
  python3 -P - "$PWD" <<'PY'
import importlib.metadata as md, json, os, sys
try:
    record = [f for f in md.distribution("twostage-cell").files or [] if f.name == "direct_url.json"]
except md.PackageNotFoundError:
    sys.exit(1)
if not record:
    sys.exit(1)
path = record[0].locate()
url = json.loads(path.read_text())
here = url.get("url") == "file://" + sys.argv[1] and url.get("dir_info", {}).get("editable")
sys.exit(0 if here and os.path.getmtime(path) >= os.path.getmtime("pyproject.toml") else 1)
PY
}
# The lock leaves pip, setuptools and wheel to the machine, but torch requires setuptools>=77.0.3
# at run time (an older base image's setuptools fails the lock's check of the environment).
python3 -P -c "import importlib.metadata as m, sys; v = [int(x) for x in m.version('setuptools').split('.')[:3] if x.isdigit()]; sys.exit(v < [77, 0, 3])" 2>/dev/null \
  || pip_install 'setuptools>=77.0.3'
installed_matches requirements.lock || pip_install --no-deps -r requirements.lock
editable_here || pip_install --no-deps -e '.[test,cluster]'
# pyenv (as on this project's machines) only sees a newly installed console script after a rehash
if command -v pyenv >/dev/null 2>&1; then pyenv rehash; fi

#!/usr/bin/env bash
# Set everything up on a fresh machine (idempotent), then run a job:
#   ./run.sh demo   render the demo building, map it, evaluate it, write runs/demo/report.html
#   ./run.sh test   the test suite
#   ./run.sh setup  only the set-up
set -euo pipefail
cd "$(dirname "$0")"
job="${1:-demo}"
shift || true

if [ ! -x .venv/bin/python ]; then
  python3 -m venv .venv
fi
# torch first, pinned to the CPU wheel: an open range would pull a multi-GB CUDA build.
.venv/bin/python -m pip install -q --disable-pip-version-check torch==2.13.0
.venv/bin/python -m pip install -q --disable-pip-version-check -e ".[test,ray]"

# Headless rendering (EGL on Mesa llvmpipe), fonts for the synthetic building, Chromium for the report test.
debs="libegl1 libegl-mesa0 libgl1-mesa-dri fonts-dejavu-core fonts-liberation chromium"
missing=""
for deb in $debs; do
  dpkg -s "$deb" >/dev/null 2>&1 || missing="$missing $deb"
done
if [ -n "$missing" ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $missing) >/dev/null \
      || echo "warning: could not install Debian packages:$missing" >&2
  else
    echo "warning: please install the Debian packages:$missing (sudo apt-get install$missing)" >&2
  fi
fi

case "$job" in
  setup) ;;
  demo) exec .venv/bin/textinplace demo "$@" ;;
  test) exec .venv/bin/python -m pytest -q "$@" ;;
  *) echo "usage: ./run.sh [demo|test|setup] [args...]" >&2; exit 2 ;;
esac

#!/usr/bin/env bash
# The cell-screen test drives Debian's chromium with Playwright (no browser download at test time).
# Install it from Debian's packages when it is missing; without root, say so and let that test skip.
set -euo pipefail
if command -v chromium >/dev/null 2>&1; then
  exit 0
fi
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
  echo "installing Debian's chromium for the screen test" >&2
  apt-get update -qq >/dev/null
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
else
  echo "chromium is not installed and cannot be installed here (needs root and apt-get): the screen test will skip" >&2
fi

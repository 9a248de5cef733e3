#!/usr/bin/env bash
# What the browser test of the live view needs, installed when missing:
# Debian's chromium (and chromium-driver) and playwright-core from the npm
# registry at the version tests/ui/package-lock.json pins. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."

if [ ! -x /usr/bin/chromium ]; then
  apt=(env DEBIAN_FRONTEND=noninteractive apt-get)
  if [ "$(id -u)" -ne 0 ]; then
    # Passwordless sudo will do (make doctor says which of the two is there).
    if command -v sudo >/dev/null 2>&1 && sudo -n true 2>/dev/null; then
      apt=(sudo -n "${apt[@]}")
    else
      echo "setup_browser: /usr/bin/chromium is missing; install Debian's chromium and chromium-driver (as root)" >&2
      exit 1
    fi
  fi
  "${apt[@]}" install -y --no-install-recommends chromium chromium-driver \
    || { "${apt[@]}" update && "${apt[@]}" install -y --no-install-recommends chromium chromium-driver; }
fi

pinned="$(node -p "require('./tests/ui/package.json').dependencies['playwright-core']")"
installed="$(node -p "require('./tests/ui/node_modules/playwright-core/package.json').version" 2>/dev/null || true)"
if [ "$installed" != "$pinned" ]; then
  # Never the browser download (`npx playwright install`): the test uses
  # Debian's Chromium.
  (cd tests/ui && PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD=1 npm ci --no-audit --no-fund --loglevel=error)
fi
echo "setup_browser: $(/usr/bin/chromium --version 2>/dev/null), playwright-core $(node -p "require('./tests/ui/node_modules/playwright-core/package.json').version")"

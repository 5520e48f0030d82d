#!/usr/bin/env bash
# Install what the browser and Foxglove-client tests need, before `bash scripts/test.sh`:
#   - Debian's chromium (apt-get; as root, which CI and the developers' machines are),
#   - the Playwright Python package (drives that system Chromium; no browser download) into .venv,
#   - the npm packages @foxglove/ws-protocol and ws (the reference Foxglove WebSocket client)
#     into .cache/npm (git-ignored), with no lock file.
# Never fails the run: whatever cannot be installed is reported LOUDLY here, and the tests that
# need it skip with a message saying so. Idempotent: what is there already is not reinstalled.
# Usage: bash scripts/install_test_deps.sh   (.ci/run calls it)
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
root="$(pwd)"

PLAYWRIGHT_REQ='playwright>=1.45,<2'
NPM_PACKAGES=(@foxglove/ws-protocol@0.8.0 ws@8.23.2)
NPM_DIR="$root/.cache/npm"
missing=()

loud() {
    echo "" >&2
    echo "!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!" >&2
    echo "!!! install_test_deps.sh: $*" >&2
    echo "!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!!" >&2
    echo "" >&2
}

bash scripts/env.sh || { loud "scripts/env.sh failed: the .venv is not usable"; exit 0; }

# 1. Chromium from Debian
if ! command -v chromium >/dev/null 2>&1; then
    if [[ "$(id -u)" == 0 ]] && command -v apt-get >/dev/null 2>&1; then
        echo "install_test_deps.sh: apt-get install chromium (about a minute)" >&2
        export DEBIAN_FRONTEND=noninteractive
        { apt-get update -qq && apt-get install -y -qq --no-install-recommends chromium >/dev/null; } \
            || loud "apt-get install chromium failed"
    else
        loud "chromium is not installed and apt-get cannot run here (not root?)"
    fi
fi
command -v chromium >/dev/null 2>&1 || missing+=("chromium (browser tests skip)")

# 2. Playwright for Python, into the repo's venv (it drives /usr/bin/chromium: no browser download)
if ! .venv/bin/python -c 'import playwright.sync_api' 2>/dev/null; then
    echo "install_test_deps.sh: pip install $PLAYWRIGHT_REQ into .venv" >&2
    .venv/bin/python -m pip install -q --disable-pip-version-check --progress-bar off "$PLAYWRIGHT_REQ" \
        2> >(grep -Ev '^WARNING: Location .* is ignored' >&2) || loud "pip install $PLAYWRIGHT_REQ failed"
fi
.venv/bin/python -c 'import playwright.sync_api' 2>/dev/null || missing+=("playwright (browser tests skip)")

# 3. The npm Foxglove WebSocket client (the Foxglove bridge's foxglove.websocket.v1 test)
if command -v npm >/dev/null 2>&1 && command -v node >/dev/null 2>&1; then
    if ! NODE_PATH="$NPM_DIR/node_modules" node -e "require('@foxglove/ws-protocol'); require('ws')" 2>/dev/null; then
        echo "install_test_deps.sh: npm install ${NPM_PACKAGES[*]} into .cache/npm" >&2
        mkdir -p "$NPM_DIR"
        npm install --prefix "$NPM_DIR" --no-audit --no-fund --no-package-lock --loglevel=error "${NPM_PACKAGES[@]}" \
            >/dev/null || loud "npm install ${NPM_PACKAGES[*]} failed"
    fi
    NODE_PATH="$NPM_DIR/node_modules" node -e "require('@foxglove/ws-protocol'); require('ws')" 2>/dev/null \
        || missing+=("@foxglove/ws-protocol (its test skips)")
else
    loud "node / npm not found: the @foxglove/ws-protocol client test skips"
    missing+=("node and npm")
fi

if ((${#missing[@]})); then
    loud "NOT AVAILABLE: ${missing[*]}. The tests that need it will SKIP."
else
    echo "install_test_deps.sh: chromium, playwright and @foxglove/ws-protocol are ready" >&2
fi
exit 0

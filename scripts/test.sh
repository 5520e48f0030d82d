#!/usr/bin/env bash
# Run the test suite in the repo's .venv: bash scripts/test.sh [pytest args...]
# With no path among the arguments the whole test/ directory runs. "No tests" is a failure.
# A test passes or fails on its own: failed tests are not re-run (TVA_NO_RERUN is accepted and
# ignored, for old scripts).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/env.sh
# the browser (Chromium, Playwright) and npm Foxglove-client test dependencies: never fails,
# says LOUDLY what could not be installed (those tests then skip with a message)
bash scripts/install_test_deps.sh

targets=(test)
for arg in "$@"; do
    if [[ "$arg" != -* && -e "${arg%%::*}" ]]; then targets=(); break; fi
done
rc=0
.venv/bin/python -m pytest -q "${targets[@]}" "$@" || rc=$?
if [[ $rc -eq 5 ]]; then
    echo "test.sh: pytest collected no tests (exit 5): failing" >&2
    exit 1
fi
exit "$rc"

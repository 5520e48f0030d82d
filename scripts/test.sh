#!/usr/bin/env bash
# Run the test suite in the repo's .venv: bash scripts/test.sh [pytest args...]
# With no path among the arguments the whole test/ directory runs. "No tests" is a failure.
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
if [[ $rc -eq 1 && "${TVA_NO_RERUN:-0}" != 1 ]]; then
    # Tests that run node processes over DDS on 2 shared cores can miss a timing bound under load
    # (a known issue, see the README). Failed tests are run once more, alone; a test that fails
    # again fails the run. TVA_NO_RERUN=1 turns this off.
    echo "test.sh: re-running the failed tests once, alone (timing-sensitive DDS tests on 2 cores)" >&2
    rc=0
    .venv/bin/python -m pytest -q --last-failed --last-failed-no-failures none "${targets[@]}" "$@" || rc=$?
fi
exit "$rc"

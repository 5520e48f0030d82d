#!/usr/bin/env bash
# Run the benchmark in the repo's .venv: bash scripts/bench.sh [tva bench args, e.g. --quick]
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/env.sh
exec .venv/bin/tva bench "$@"

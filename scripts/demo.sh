#!/usr/bin/env bash
# Run the tva demo in the repo's .venv: bash scripts/demo.sh [tva demo args...]
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/env.sh
exec .venv/bin/tva demo "$@"

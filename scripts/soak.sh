#!/usr/bin/env bash
# Soak: one hour of engine time (3600 s) at x10 (about 6 min wall) with source, solver and monitor
# as processes over Fast DDS; prints resident memory per node (start, end of warm-up, end, growth),
# cycles published / solved / monitored / dropped, CPU, wall time; exit 1 if memory grew by 5 MB or
# more after the warm-up or any cycle was dropped.
#   bash scripts/soak.sh [--engine-s S] [--time-scale X] [--record]
# The CI test (test/test_soak.py) is the same run, shorter: TVA_SOAK_ENGINE_S (default 360 s).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
bash scripts/env.sh
start=$(date +%s)
rc=0
.venv/bin/python test/test_soak.py --engine-s 3600 --time-scale 10 "$@" || rc=$?
echo "soak.sh: $(( $(date +%s) - start )) s wall, exit code $rc"
exit "$rc"

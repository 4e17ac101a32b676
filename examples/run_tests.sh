#!/usr/bin/env bash
# The test command (what CI runs): set up the venv on a fresh machine, lint, then run the whole test suite.
# Extra arguments go to pytest, e.g. `bash examples/run_tests.sh -k caat_act -x`.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$ROOT/examples/setup_env.sh" "sim,pi,test"
cd "$ROOT"
echo "[tests] ruff check"
ruff check lerobot_caat lerobot_policy_caat tests examples benchmarks
echo "[tests] pytest"
set +e
python -m pytest tests "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
    echo "[tests] ERROR: pytest collected no tests" >&2
fi
exit "$rc"

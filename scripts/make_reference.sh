#!/usr/bin/env bash
# Re-measure every number of the README over seeds: runs the jobs of scripts/reference_tables.py
# into outputs/reference/ (figures and metrics kept in git; rollout.npz is not), writes
# outputs/reference/tables.md and pastes it into the README. With --time-tests it also times
# the README's test command.
set -euo pipefail
cd "$(dirname "$0")/.."
export MPLBACKEND=Agg
python scripts/reference_tables.py
if [[ "${1:-}" == "--time-tests" ]]; then
    start=$(date +%s)
    python -m pytest -q
    echo "pytest: $(( $(date +%s) - start )) s on $(nproc) cores"
    start=$(date +%s)
    python -m pytest -q -m slow  # the tests a plain pytest leaves out (CI runs both)
    echo "pytest -m slow: $(( $(date +%s) - start )) s on $(nproc) cores"
fi

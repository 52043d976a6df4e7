#!/usr/bin/env bash
# Set up (idempotent) and run the whole test suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
# One-node Slurm for tests/test_slurm.py (docs/CLUSTER.md): where it cannot start those tests skip; CI needs it.
bash scripts/cluster.sh up || { [ "${CI:-}" != true ] || exit 1; echo "test.sh: no Slurm, its tests skip" >&2; }
# Two worker processes, one per core, each running whole test files (pytest-xdist --dist loadfile):
# twice as fast here, and no one process carries every file's GL and torch state to the end.
exec .venv/bin/python -m pytest -n "${FLOWREEL_TEST_WORKERS:-2}" --dist loadfile "$@"

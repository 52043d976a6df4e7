#!/usr/bin/env bash
# Set up (idempotent), then run the main demo job on the shipped default model and print where the
# page is. Extra arguments go to `flowreel run` (e.g. --out-root /tmp/out, --jobs 2).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export HF_HUB_OFFLINE=1 TRANSFORMERS_OFFLINE=1
exec .venv/bin/flowreel run jobs/demo.yaml "$@"

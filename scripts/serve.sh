#!/usr/bin/env bash
# Set everything up and run `tomoseg serve` on the embedded default (no Redis, no Docker).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/bootstrap.sh
exec .venv/bin/tomoseg serve "$@"

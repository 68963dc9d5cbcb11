#!/usr/bin/env bash
# The whole test suite, set-up included: lint (ruff), types (mypy), import boundaries and
# every test, against the shared reference data in ../shared/data.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh --test
exec .venv/bin/python -m pytest "$@"

#!/usr/bin/env bash
# Set up, then run `andon demo` on the embedded demo scene (extra arguments go to it).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
exec .venv/bin/andon demo "$@"

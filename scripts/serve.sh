#!/usr/bin/env bash
# The main command: install the runtime (no torch) and start the service with the shipped
# model and the default character.
set -euo pipefail
cd "$(dirname "$0")/.."
python -m pip install -q -e .
exec live2d-sync serve "$@"

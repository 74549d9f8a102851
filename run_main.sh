#!/usr/bin/env bash
# The main job on the bundled default data: read the bundled real bag, apply the arm
# model's observation transform to every sample and print what it found.
# Extra arguments go to reach_arm_report (see ./run_main.sh --help).
set -euo pipefail
cd "$(dirname "$0")"
source scripts/ensure_venv.sh
exec reach_arm_report "$@"

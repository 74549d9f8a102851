#!/usr/bin/env bash
# The whole test suite (unit, style, purity, data and bag tests) in the project's venv.
# Extra arguments go to pytest, e.g. ./run_tests.sh -k arm_model
set -euo pipefail
cd "$(dirname "$0")"
source scripts/ensure_venv.sh
# Isolate ROS traffic of this test session: own domain id, loopback only.
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-$(( (RANDOM % 90) + 10 ))}
# pytest exits 5 when it collected no tests; that is a failure here too.
exec python -m pytest "$@"

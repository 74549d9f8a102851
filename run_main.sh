#!/usr/bin/env bash
# The main job on the bundled default data (bags/ue_adl_adl003_adl008, real recordings):
#  1. the arm model's observation transform on every sample (reach_arm_report);
#  2. the paper's prediction experiment on the bag (reach_evaluate --bag): per person, arm
#     and task, the hybrid predictor (ProMP seeded by the composite-cost OCP, updated after
#     every reach, phase estimated online) against the baselines, from 30 % observed.
# Results go to out/ (JSON, markdown, PNG). Extra arguments go to reach_evaluate.
set -euo pipefail
cd "$(dirname "$0")"
source scripts/ensure_venv.sh
mkdir -p out
reach_arm_report --json out/arm_report.json
echo
reach_evaluate --bag bags/ue_adl_adl003_adl008 --out out/evaluation --held-out '' "$@"

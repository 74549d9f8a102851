#!/usr/bin/env bash
# The main job on the bundled default data (bags/ue_adl_adl003_adl008, real recordings):
#  1. the arm model's observation transform on every sample (reach_arm_report, seconds);
#  2. the end-to-end ROS pipeline (reach_pipeline, about 3 minutes): one predictor node per
#     person and arm plus the IOC worker, the bag replayed at real time with /clock, the
#     predictions recorded (MCAP), an accuracy / latency / model round-trip summary and a
#     Rerun recording (out/pipeline/summary.md, summary.json, pipeline.rrd);
#  3. with --offline: also the paper's offline prediction experiment on the bag
#     (reach_evaluate --bag, about 1.5 minutes more; out/evaluation).
# Other arguments go to reach_pipeline (e.g. --rate 2, --namespaces /adl003/right).
# ROS traffic stays on this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) on a random
# ROS_DOMAIN_ID unless they are set.
set -euo pipefail
cd "$(dirname "$0")"
source scripts/ensure_venv.sh
export ROS_AUTOMATIC_DISCOVERY_RANGE=${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}
export ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-$(( (RANDOM % 90) + 10 ))}
offline=0
pipeline_args=()
for arg in "$@"; do
  if [ "$arg" = --offline ]; then offline=1; else pipeline_args+=("$arg"); fi
done
mkdir -p out
reach_arm_report --json out/arm_report.json
echo
reach_pipeline bags/ue_adl_adl003_adl008 --out out/pipeline ${pipeline_args[@]+"${pipeline_args[@]}"}
if [ "$offline" = 1 ]; then
  echo
  reach_evaluate --bag bags/ue_adl_adl003_adl008 --out out/evaluation --held-out
fi

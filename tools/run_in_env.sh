#!/usr/bin/env bash
# Run a command inside the project's ROS environment: tools/run_in_env.sh kinematics --ros-args ...
set -eo pipefail
source "$(dirname "$0")/env.sh"
exec "$@"

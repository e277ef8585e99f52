#!/usr/bin/env bash
# One-step set-up: .venv with the pinned ROS 2 Jazzy wheels, then colcon builds par4_msgs and par4_ros
# into install/ (the standard ROS layout). Each step is skipped when its inputs have not changed.
set -euo pipefail
top=$(cd "$(dirname "$0")/.." && pwd)
cd "$top"
venv="$top/.venv"

python_for_venv() {
  for candidate in python3.11 python3.12; do
    command -v "$candidate" >/dev/null 2>&1 && { echo "$candidate"; return; }
  done
  echo "setup: need python3.11 or python3.12 (the ros-jazzy wheels exist for those only)" >&2
  exit 1
}

if [ ! -x "$venv/bin/python" ]; then
  echo "setup: creating $venv"
  "$(python_for_venv)" -m venv "$venv"
fi

deps_hash=$(cat requirements.txt constraints.txt tools/fix_wheel_paths.py | sha256sum | cut -d' ' -f1)
if [ "$(cat "$venv/.deps-hash" 2>/dev/null)" != "$deps_hash" ]; then
  echo "setup: installing pinned dependencies"
  "$venv/bin/python" -m pip install --quiet --disable-pip-version-check -r requirements.txt -c constraints.txt
  # The wheels' CMake exports name their build machine's paths; point them into this venv.
  "$venv/bin/python" tools/fix_wheel_paths.py "$venv"
  echo "$deps_hash" > "$venv/.deps-hash"
  rm -f build/.build-hash
fi

# Rebuild only when a build input changed (Python sources are symlinked, so edits need no rebuild).
build_hash=$( { echo "$deps_hash"; find tools/setup.sh par4_msgs_spec package.xml setup.py setup.cfg resource config launch \
  -type f -print0 | sort -z | xargs -0 sha256sum; } | sha256sum | cut -d' ' -f1)
if [ "$(cat build/.build-hash 2>/dev/null)" != "$build_hash" ] || [ ! -f install/setup.bash ]; then
  echo "setup: colcon build (par4_msgs, par4_ros)"
  mkdir -p build
  export AMENT_PREFIX_PATH="$venv" CMAKE_PREFIX_PATH="$venv"
  export PATH="$venv/bin:$PATH"
  "$venv/bin/colcon" --log-base build/log build --base-paths "$top" "$top/par4_msgs_spec" --build-base build --install-base install \
    --symlink-install --event-handlers console_cohesion- summary- status- \
    --cmake-args -DBUILD_TESTING=OFF "-DPython3_EXECUTABLE=$venv/bin/python" \
    > build/colcon.log 2>&1 || { tail -n 60 build/colcon.log; echo "setup: colcon build failed (build/colcon.log)"; exit 1; }
  echo "$build_hash" > build/.build-hash
fi
echo "setup: ready"

#!/usr/bin/env bash
# Build and install the hev_ems_msgs interface package into a Python venv that holds the ROS 2
# wheels from PyPI, with plain CMake (no colcon, no sourcing). On a real ROS 2 install use
# `colcon build --packages-select hev_ems_msgs` instead; the package is a standard ament_cmake one.
#
#   tools/build_msgs.sh [VENV]        (default: .venv)
#
# Installs the Python module into the venv's site-packages, the .msg/.json files into
# VENV/share/hev_ems_msgs/msg/ and the ament index marker into VENV/share/ament_index/.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -d "${1:-.venv}" ] || { echo "build_msgs.sh: no venv at ${1:-.venv} (run make setup first)" >&2; exit 2; }
VENV=$(cd "${1:-.venv}" && pwd)
BUILD=${BUILD_DIR:-build/msgs}
JOBS=${JOBS:-$(nproc 2>/dev/null || echo 2)}
PY="$VENV/bin/python"
mkdir -p "$BUILD"
[ -x "$PY" ] || { echo "build_msgs.sh: no Python at $PY" >&2; exit 2; }
# A build folder configured for another venv would install there: start it afresh.
if [ -f "$BUILD/CMakeCache.txt" ] && ! grep -q "CMAKE_INSTALL_PREFIX:PATH=$VENV\$" "$BUILD/CMakeCache.txt"; then
  rm -rf "$BUILD"
fi
cmake -S msg_defs/hev_ems_msgs -B "$BUILD" \
  -DCMAKE_INSTALL_PREFIX="$VENV" \
  -DCMAKE_PREFIX_PATH="$VENV" \
  -DPython3_EXECUTABLE="$PY" \
  -DPython3_FIND_VIRTUALENV=ONLY \
  -DBUILD_TESTING=OFF \
  -DCMAKE_BUILD_TYPE=Release \
  -DCMAKE_PROJECT_INCLUDE="$PWD/cmake/fix_python_include.cmake" \
  >"$BUILD/configure.log" 2>&1 || { cat "$BUILD/configure.log" >&2; exit 1; }
cmake --build "$BUILD" -j "$JOBS" >"$BUILD/build.log" 2>&1 || { tail -50 "$BUILD/build.log" >&2; exit 1; }
cmake --install "$BUILD" >"$BUILD/install.log" 2>&1 || { tail -30 "$BUILD/install.log" >&2; exit 1; }
# Check: the module imports in the venv (rclpy's bootstrap sets LD_LIBRARY_PATH itself).
"$PY" -c "from hev_ems_msgs.msg import PowertrainDemand, TorqueSplit, PowertrainState" \
  || { echo "build_msgs.sh: hev_ems_msgs installed but does not import" >&2; exit 1; }
echo "hev_ems_msgs built and installed into $VENV"

#!/usr/bin/env bash
# Build and test gear_twin in a throw-away colcon workspace, as a ROS 2 developer would:
#   colcon build && colcon test && colcon test-result
# PyPI colcon (colcon-common-extensions) is installed into the venv on first use. `colcon test`
# exits 0 even when tests fail, so the verdict comes from `colcon test-result`.
# Environment: PY (python of the venv, default .venv/bin/python), KEEP_WS=1 keeps the workspace,
# COLCON_PYTEST_K (a pytest -k expression, e.g. "node or inputs") narrows the pytest run.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
PY=${PY:-$ROOT/.venv/bin/python}
BIN=$(dirname "$PY")
COLCON_VERSION=0.3.0
start=$(date +%s)

if [ ! -x "$BIN/colcon" ]; then
  echo "colcon_check: installing colcon-common-extensions==$COLCON_VERSION into $BIN"
  "$PY" -m pip install --quiet --disable-pip-version-check \
    "colcon-common-extensions==$COLCON_VERSION"
fi
export PATH="$BIN:$PATH"

WS=$(mktemp -d -t gear_twin_colcon.XXXXXX)
if [ "${KEEP_WS:-0}" != 1 ]; then
  trap 'rm -rf "$WS"' EXIT
fi
mkdir -p "$WS/src/gear_twin"
# The package as it is in this tree (tracked or not), without venv, VCS and build outputs.
tar -C "$ROOT" --exclude=./.venv --exclude=./.git --exclude=./build --exclude=./install \
  --exclude=./log --exclude=./out --exclude=./cache --exclude='*.egg-info' \
  --exclude='__pycache__' -cf - . | tar -C "$WS/src/gear_twin" -xf -

cd "$WS"
echo "colcon_check: workspace $WS"
colcon build --event-handlers console_cohesion- summary+ --packages-select gear_twin
# The installed package must be found through the ament index like on a ROS install.
(
  set +u
  # shellcheck disable=SC1091
  . install/local_setup.bash
  set -u
  "$PY" - <<'PYEOF'
import os
from ament_index_python.packages import get_package_share_directory
share = get_package_share_directory('gear_twin')
for f in ('package.xml', 'config/twin_node.yaml', 'config/paper_gearset.yaml'):
    assert os.path.isfile(os.path.join(share, f)), f'{f} missing from {share}'
lib = os.path.join(os.path.dirname(os.path.dirname(share)), 'lib', 'gear_twin')
assert os.path.isfile(os.path.join(lib, 'gear_twin_node')), f'gear_twin_node missing in {lib}'
print('colcon_check: install space ok:', share)
PYEOF
)
pytest_args=(-p no:cacheprovider)
if [ -n "${COLCON_PYTEST_K:-}" ]; then
  pytest_args+=(-k "$COLCON_PYTEST_K")
fi
test_status=0
colcon test --packages-select gear_twin --event-handlers console_direct- summary+ \
  --pytest-args "${pytest_args[@]}" || test_status=$?
status=0
result=$(colcon test-result --verbose --test-result-base build/gear_twin) || status=$?
echo "$result"
# No result file at all (pytest crashed or collected nothing) is a failure too.
if echo "$result" | grep -q '^Summary: 0 tests'; then
  echo "colcon_check: no test results" >&2
  status=1
fi
if [ "$test_status" -ne 0 ] && [ "$status" -eq 0 ]; then
  echo "colcon_check: colcon test exited $test_status" >&2
  status=$test_status
fi
echo "colcon_check: colcon test-result exited $status after $(( $(date +%s) - start )) s"
exit "$status"

#!/usr/bin/env bash
# Build ArduCopter SITL from an ArduPilot source tree outside this repository, for the optional
# tests/test_ardupilot_sitl.py. Nothing of ArduPilot is kept in this repository.
#
#   bash tests/build_ardupilot_sitl.sh /path/to/ardupilot
#   export DACM_ARDUPILOT_SITL=/path/to/ardupilot/build/sitl/bin/arducopter
#   .venv/bin/python -m pytest -q tests/test_ardupilot_sitl.py
#
# The tree needs its submodules (modules/waf, modules/mavlink, modules/DroneCAN/*): a clone made
# with --recurse-submodules, or `git submodule update --init --recursive` run in it. ArduPilot's
# build wants a C++ compiler and a few Python packages, installed here into a venv beside the tree.
set -euo pipefail
SRC="${1:-${ARDUPILOT_SRC:-}}"
if [[ -z "$SRC" || ! -f "$SRC/waf" ]]; then
    echo "usage: $0 ARDUPILOT_SOURCE_TREE (a checkout of ArduPilot/ardupilot with its submodules)" >&2
    exit 2
fi
SRC="$(cd "$SRC" && pwd)"
if [[ ! -f "$SRC/modules/waf/waf-light" || ! -d "$SRC/modules/mavlink/message_definitions" ]]; then
    echo "$SRC has no submodules: run 'git submodule update --init --recursive' in it" >&2
    exit 2
fi
VENV="$SRC/.sitl-venv"
if [[ ! -x "$VENV/bin/python" ]]; then
    python3 -m venv "$VENV"
    # ArduPilot's build needs empy 3 (its generators break on empy 4), pexpect and future.
    "$VENV/bin/pip" install --quiet 'empy==3.3.4' pexpect future pymavlink dronecan setuptools
fi
cd "$SRC"
PATH="$VENV/bin:$PATH" python ./waf configure --board sitl
PATH="$VENV/bin:$PATH" python ./waf copter
BIN="$SRC/build/sitl/bin/arducopter"
test -x "$BIN"
echo "built: $BIN"
echo "export DACM_ARDUPILOT_SITL=$BIN"

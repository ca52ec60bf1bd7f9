#!/usr/bin/env bash
# Prints the path of a Python 3.12 interpreter for the LeRobot environment (lerobot 0.7 needs
# Python >= 3.12; ManiSkill's motion planner in the main environment has no wheels past 3.12,
# which is why the two environments are apart). Tries $LEROBOT_PYTHON, python3.12 on PATH,
# then pyenv's installed versions; exits 1 with a message naming what to install otherwise.
set -euo pipefail

works() { "$1" -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 12) else 1)' 2>/dev/null; }

for candidate in "${LEROBOT_PYTHON:-}" python3.12; do
    if [ -n "$candidate" ] && command -v "$candidate" >/dev/null 2>&1 && works "$candidate"; then
        command -v "$candidate"
        exit 0
    fi
done
root="${PYENV_ROOT:-$HOME/.pyenv}"
for candidate in "$root"/versions/3.12*/bin/python3.12; do
    if [ -x "$candidate" ] && works "$candidate"; then
        echo "$candidate"
        exit 0
    fi
done
echo "no Python 3.12 found for the LeRobot environment: install one (e.g. 'pyenv install 3.12'," \
     "or your system's python3.12 package) and point LEROBOT_PYTHON at it, or skip that" \
     "environment with 'make setup LEROBOT=0'" >&2
exit 1

#!/usr/bin/env bash
# Install AvatarGo into one virtual environment per supported Blender (bpy 5.0 and bpy 4.5 LTS),
# run the linter and the type checker once, then the whole test suite in each.
# Usage: bash tests/run.sh [pytest args...]
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null || PY=python3
status=0
linted=0
for bpyver in "5.0.1" "4.5.*"; do
  venv=".venv-bpy-${bpyver//[.*]/}"
  if [ ! -x "$venv/bin/python" ]; then "$PY" -m venv "$venv"; fi
  "$venv/bin/python" -m pip install -q --disable-pip-version-check "bpy==${bpyver}" -e ".[test]"
  if [ "$linted" = 0 ]; then
    echo "== ruff, mypy =="
    "$venv/bin/ruff" check . || status=1
    "$venv/bin/mypy" || status=1
    linted=1
  fi
  echo "== bpy $("$venv/bin/python" -c 'import bpy; print(bpy.app.version_string)') =="
  "$venv/bin/python" -m pytest "$@" || status=$?
done
exit $status

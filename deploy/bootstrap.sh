#!/usr/bin/env bash
# Make (or refresh) the project's virtual environment in .venv with every extra installed.
# Safe to run twice: an existing .venv is reused and the install is a no-op when current.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
"$PY" -c 'import sys; sys.exit(sys.version_info < (3, 11))' || { echo "bootstrap: Python 3.11+ needed, got $("$PY" -V)" >&2; exit 2; }
[ -x .venv/bin/python ] || "$PY" -m venv .venv
# (Some machines have pip find-links folders that do not exist; that warning is noise.)
.venv/bin/python -m pip install -q --disable-pip-version-check -e '.[test,plot,gym]' 2>&1 \
  | { grep -v "is neither a file nor a directory" || true; }
[ "${PIPESTATUS[0]}" -eq 0 ] || { echo "bootstrap: pip install failed" >&2; exit 1; }

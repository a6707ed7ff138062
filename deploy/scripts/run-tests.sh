#!/usr/bin/env bash
# `make test`: the whole suite against real servers started here. pytest's exit code 5 (no
# tests collected) is a failure, never a silent pass.
set -euo pipefail
cd "$(dirname "$0")/../.."
set +e
deploy/scripts/run-with-services.sh .venv/bin/python -m pytest -q "$@"
rc=$?
set -e
if [ "$rc" -eq 5 ]; then
  echo "run-tests: pytest collected no tests; failing" >&2
  exit 1
fi
exit $rc

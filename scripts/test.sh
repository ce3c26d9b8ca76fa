#!/usr/bin/env bash
# Install urbanmodel with its test extras into .venv (if needed), lint, type-check
# and run the test suite (warnings are errors). Extra arguments go to pytest.
source "$(dirname "${BASH_SOURCE[0]}")/_env.sh"
ensure_env "[test]"
cd "$ROOT"
"$VENV/bin/ruff" check pipeline workers tests benchmarks
"$VENV/bin/ruff" format --check pipeline workers tests benchmarks
"$VENV/bin/mypy" workers pipeline
exec "$VENV/bin/python" -m pytest -p no:cacheprovider "$@"

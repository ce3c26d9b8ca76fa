# Shared by scripts/demo.sh and scripts/test.sh: a project venv with pinned versions.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${URBANMODEL_VENV:-$ROOT/.venv}"
PY="${PYTHON:-python3}"
ensure_env() {  # ensure_env EXTRAS   e.g. "" or "[test]"
    local extras="$1"
    if [ ! -x "$VENV/bin/python" ]; then
        "$PY" -m venv "$VENV"
    fi
    local stamp="$VENV/.urbanmodel-installed$extras"
    if [ ! -f "$stamp" ] || [ "$ROOT/pyproject.toml" -nt "$stamp" ] || [ "$ROOT/constraints.txt" -nt "$stamp" ]; then
        "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check \
            -c "$ROOT/constraints.txt" -e "$ROOT$extras"
        touch "$stamp"
    fi
}

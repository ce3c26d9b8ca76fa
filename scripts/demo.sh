#!/usr/bin/env bash
# Install urbanmodel into .venv (if needed) and run the whole job on the embedded
# synthetic city block. Extra arguments go to `urbanmodel demo`.
source "$(dirname "${BASH_SOURCE[0]}")/_env.sh"
ensure_env ""
out="${URBANMODEL_DEMO_OUT:-$ROOT/out/demo}"
exec "$VENV/bin/urbanmodel" demo --out "$out" "$@"

# Sourced by tools/demo, tools/test and tools/bench: makes .venv with robotd and the given extras installed.
# Reinstalls only when pyproject.toml or the extras change, so repeated runs start at once.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
EXTRAS="$1"
if [ ! -x "$VENV/bin/python" ]; then
    echo "setting up $VENV (first run only) ..." >&2
    python3 -m venv "$VENV"
fi
STAMP="$VENV/.robotd-installed"
WANT="$(cat "$ROOT/pyproject.toml" | sha256sum | cut -c1-16) $EXTRAS"
if [ ! -f "$STAMP" ] || ! grep -qxF "$WANT" "$STAMP"; then
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --upgrade pip >&2
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check -e "$ROOT[$EXTRAS]" >&2
    echo "$WANT" >> "$STAMP"
fi
PY="$VENV/bin/python"

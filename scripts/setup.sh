#!/usr/bin/env bash
# Set up the project in the virtual environment ./.venv (created if missing).
# Installs PyTorch's CPU build only when no torch is importable there, so a CUDA torch you put in
# .venv yourself is kept; then the project itself (editable) with its test extras, Ray Tune and the
# documentation tools. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=.venv
[ -x "$VENV/bin/python" ] || python3 -m venv "$VENV"
PY="$VENV/bin/python"
if ! "$PY" -c "import torch" 2>/dev/null; then
    echo "setup: installing the CPU build of PyTorch into $VENV"
    "$PY" -m pip install -q "torch==2.13.0" --extra-index-url https://download.pytorch.org/whl/cpu
fi
# the project with its test extras, the optional Ray Tune of `ncpa-bench sweep` (its tests use it) and
# the docs extra (Sphinx, MyST, furo: the documentation site that .ci/run builds);
# the torch in .venv is pinned, so that no dependency (torchrl, tianshou, ...) moves it
CONSTRAINTS="$(mktemp)"
trap 'rm -f "$CONSTRAINTS"' EXIT
"$PY" -c 'import torch; print("torch==" + torch.__version__)' > "$CONSTRAINTS"
"$PY" -m pip install -q -c "$CONSTRAINTS" -e ".[test,sweep,docs]"
echo "setup: ready ($("$PY" -c 'import torch, ncpa_gym; print("torch", torch.__version__, "| ncpa_gym", ncpa_gym.__version__)'))"

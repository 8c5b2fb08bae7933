#!/usr/bin/env bash
# Makes the benchmark-only PyTorch venv target/torch-venv from benches/requirements-torch.txt,
# and remakes it when that file changes (the hash it was made from is kept in
# target/torch-venv/.requirements.sha256, as .ci/test does for .venv). Does nothing when it is
# up to date. Prints the venv's python path on the last line. The test command runs it too (for
# stable-baselines3's check_env test).
# WMRUN_BASE_PYTHON picks the base interpreter (default python3).
set -euo pipefail
cd "$(dirname "$0")/.."
venv=target/torch-venv
req=benches/requirements-torch.txt
req_hash="$(sha256sum "$req" | cut -d' ' -f1)"
if [ ! -x "$venv/bin/python" ] || [ "$(cat "$venv/.requirements.sha256" 2>/dev/null)" != "$req_hash" ]; then
    echo "== making $venv from $req (torch from PyPI is the CUDA build: about 2.5 GB of downloads)" >&2
    start=$(date +%s)
    rm -rf "$venv"
    mkdir -p target
    "${WMRUN_BASE_PYTHON:-python3}" -m venv "$venv"
    "$venv/bin/python" -m pip install -q --disable-pip-version-check -r "$req"
    "$venv/bin/python" -c 'import torch; torch.ones(1)'
    echo "$req_hash" > "$venv/.requirements.sha256"
    echo "== $venv made in $(( $(date +%s) - start )) s, $(du -sh "$venv" | cut -f1)" >&2
fi
echo "$PWD/$venv/bin/python"

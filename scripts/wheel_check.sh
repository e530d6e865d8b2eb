#!/usr/bin/env bash
# Build the wheel, install it into a clean venv (no checkout on the path) and run
# scripts/wheel_check.py: first with the wheel alone, then with SB3, TorchRL, skrl, Tianshou,
# PufferLib and moviepy, last with RLlib (which pins an older Gymnasium).
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
"$repo/.venv/bin/maturin" build --release --quiet --out "$work/dist" --manifest-path "$repo/Cargo.toml"
python3 -m venv "$work/venv"
pip="$work/venv/bin/pip"
$pip install --quiet --upgrade pip
$pip install --quiet "$work"/dist/*.whl
cd "$work"
PATH="$work/venv/bin:$PATH" "$work/venv/bin/python" "$repo/scripts/wheel_check.py" core "$repo/README.md" "$repo"/docs/*.md
# The clients, pinned to the versions the project is tested with.
$pip install --quiet -r "$repo/requirements-train.txt" -r "$repo/requirements-clients.txt"
# PufferLib 3 pins torch==2.9.0; its emulation and vector layers run on the train extra's
# torch, so it goes in without its dependencies (requirements-puffer.txt lists what they import).
$pip install --quiet --no-deps -r "$repo/requirements-puffer.txt"
PATH="$work/venv/bin:$PATH" MPLBACKEND=Agg "$work/venv/bin/python" "$repo/scripts/wheel_check.py" clients
# RLlib last: ray[rllib] pins gymnasium 1.2.2 (so this stage also runs the wheel on it).
$pip install --quiet -r "$repo/requirements-rllib.txt"
PATH="$work/venv/bin:$PATH" "$work/venv/bin/python" "$repo/scripts/wheel_check.py" rllib

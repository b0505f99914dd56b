#!/usr/bin/env bash
# The main job on the bundled samples: transform the Colin27 T1 MRI (real scan) and the
# synthetic CT phantom, print bytes and error per level, verify the exact round trip.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e .
.venv/bin/haarvol transform samples/data/colin27_t1.nii.gz
.venv/bin/haarvol info samples/data/colin27_t1.vols
.venv/bin/haarvol transform samples/data/colin27_t1.vols --levels 4
.venv/bin/haarvol transform phantom:128

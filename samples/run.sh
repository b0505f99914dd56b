#!/usr/bin/env bash
# The main job on the bundled samples, the thesis' pipeline: encode the real Colin27 T1
# MRI (in the thesis' own VOL format) into a progressive Haar store, then stream it back
# level by level, coarse first, printing bytes, time and error per level; also the exact
# in-memory round trip of the MRI and of the synthetic CT phantom.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[io]"
.venv/bin/haarvol transform samples/data/colin27_t1.nii.gz
.venv/bin/haarvol info samples/data/colin27_t1.vols
.venv/bin/haarvol encode samples/data/colin27_t1.vols .venv/colin27.zarr --overwrite
.venv/bin/haarvol info .venv/colin27.zarr
.venv/bin/haarvol stream .venv/colin27.zarr
.venv/bin/haarvol transform phantom:128

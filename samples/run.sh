#!/usr/bin/env bash
# The main job on the bundled samples, the thesis' pipeline: encode the real Colin27 T1
# MRI (in the thesis' own VOL format) into a progressive Haar store, then stream it back
# level by level, coarse first, printing bytes, time and error per level (and again in the
# error-bounded lossy mode, every voxel within 2 of the scan); also the exact
# in-memory round trip of the MRI and of the synthetic CT phantom, and a contact sheet of
# the levels rendered headless (.venv/contact-sheet-colin27.png), and a Blender scene with
# the sample refined to full resolution (.venv/colin27.blend: open it with blender).
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
.venv/bin/python -m pip install -q -e ".[io,render,blender]"
# EGL on Mesa llvmpipe for the headless renderer (no display, no GPU needed)
# and the X/GL libraries the bpy module links against (it opens no display)
missing=$(for p in libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1 libx11-6 libxrender1 libxfixes3 libxi6 \
        libxkbcommon0 libxext6 libsm6 libgl1; do dpkg -s "$p" >/dev/null 2>&1 || echo "$p"; done)
if [ -n "$missing" ]; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $missing
fi
.venv/bin/haarvol transform samples/data/colin27_t1.nii.gz
.venv/bin/haarvol info samples/data/colin27_t1.vols
.venv/bin/haarvol encode samples/data/colin27_t1.vols .venv/colin27.zarr --overwrite
.venv/bin/haarvol verify .venv/colin27.zarr
.venv/bin/haarvol info .venv/colin27.zarr
.venv/bin/haarvol stream .venv/colin27.zarr
# the error-bounded lossy mode: every voxel within 2 of the scan, levels still coarse to fine
.venv/bin/haarvol encode samples/data/colin27_t1.vols .venv/colin27-lossy.zarr --max-error 2 --overwrite
.venv/bin/haarvol stream .venv/colin27-lossy.zarr
.venv/bin/haarvol render .venv/colin27.zarr --all-levels --azimuth 60 --elevation 15 -o .venv/contact-sheet-colin27.png
echo "contact sheet of the levels: .venv/contact-sheet-colin27.png"
# Blender (bpy as a module stands in for blender -b): refine the sample to full resolution
# as a volume object and as a plane stack, and save the scene
BLENDER_USER_RESOURCES=.venv/blender-user \
    .venv/bin/python samples/stream_to_blend.py -- .venv/colin27.zarr --target both --save .venv/colin27.blend
.venv/bin/haarvol transform phantom:128

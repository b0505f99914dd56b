"""Exports of an unknown-frame store, through calls that existed before world frames: the
golden files in ``golden/unknown_frame`` are what haarvol wrote at commit c6d7d2c (before
issue 15), and a store with the "unknown" frame must still write exactly them.

Regenerate (only on purpose, with the code whose files are the reference):
``python tests/export/golden_unknown_frame.py tests/export/golden/unknown_frame``.

Only names that both the old and the new code have are used here. A ``.vdb`` file holds a
random UUID per write, and its grids' metadata the store's URL (a temporary folder) and
haarvol's version, and its header the OpenVDB file and library versions (224 from the
OpenVDB of bpy 5.0, 225 from that of bpy 5.3: the same grids): :func:`normalised_vdb`
masks those, and the file offsets of each grid that follow from their lengths, nothing else.
"""

from __future__ import annotations

import json
import struct
import sys
from pathlib import Path
from typing import Any

import nibabel as nib
import numpy as np

import haarvol
from haarvol.io.exports.levels import export
from haarvol.io.exports.openvdb import write_vdb
from haarvol.io.exports.pyvista import level_geometry, to_pyvista
from haarvol.volume.phantom import shepp_logan

SHAPE = (8, 11, 14)                  # (z, y, x): no axis divides by 4
ZOOMS = (0.7, 1.3, 2.1)              # NIfTI pixdim (dx, dy, dz): spacing (2.1, 1.3, 0.7) as float32
ORIGIN = (1.5, -2.25, 3.0)           # (z, y, x)
ROI = ((2, 7), (3, 9), (1, 12))
_UUID = slice(21, 57)                # magic, file version, library version, offsets flag: then 36 characters
_TREE = b"Tree_float_5_4_3"          # a FloatGrid's tree type


def unknown_frame_nifti(path: Path) -> Path:
    """A NIfTI with neither sform nor qform (codes 0): the unknown frame of its pixdim."""
    data = shepp_logan(SHAPE)
    image = nib.Nifti1Image(np.ascontiguousarray(data.transpose(2, 1, 0)), None)
    image.header.set_zooms(ZOOMS)
    image.header.set_sform(None, code=0)
    image.header.set_qform(None, code=0)
    nib.save(image, str(path))
    return path


def _hex(values: Any) -> list[str]:
    return [float(v).hex() for v in np.asarray(values, np.float64).ravel()]


def legacy_outputs(folder: Path) -> dict[str, Any]:
    """Write the reference exports into ``folder``; returns the pyvista numbers (also in ``pyvista.json``)."""
    folder.mkdir(parents=True, exist_ok=True)
    work = folder / "work"
    work.mkdir(exist_ok=True)
    store = str(work / "head.zarr")
    haarvol.encode(unknown_frame_nifti(work / "head.nii"), store, levels=2)
    export(store, all_levels=True, vdb=folder / "vdb", usd=folder / "head.usda", name="head")
    export(store, level=0, roi=ROI, vdb=folder / "roi", usd=folder / "roi.usda", origin=ORIGIN, name="roi")
    opened = haarvol.open(store)
    coarse = opened.read(2)
    write_vdb(folder / "direct.vdb", coarse[1:, :, 1:], spacing=opened.spacing, level=2, lo=(1, 0, 1),
              origin=ORIGIN, source="golden", levels=2)
    grids = []
    for result in opened.refine(opened.request(0, roi=ROI)):
        grid = to_pyvista(result, opened.spacing, ORIGIN)
        grids.append({"level": result.level, "dimensions": list(grid.dimensions), "spacing": _hex(grid.spacing),
                      "origin": _hex(grid.origin), "direction": _hex(grid.direction_matrix)})
    numbers = {"spacing": _hex(opened.spacing), "grids": grids,
               "level_geometry": [_hex(v) for v in level_geometry(opened.spacing, 1, ORIGIN, (2, 1, 3))]}
    (folder / "pyvista.json").write_text(json.dumps(numbers, indent=1) + "\n")
    for path in work.rglob("*"):
        if path.is_file():
            path.unlink()
    for path in sorted(work.rglob("*"), reverse=True):
        path.rmdir()
    work.rmdir()
    return numbers


def _mask_string(raw: bytes, key: str) -> bytes:
    """``raw`` with the value of the string metadata ``key`` replaced by a placeholder."""
    name = struct.pack("<I", len(key)) + key.encode() + struct.pack("<I", 6) + b"string"
    out, start = bytearray(), 0
    while (at := raw.find(name, start)) >= 0:
        value = at + len(name)
        (length,) = struct.unpack("<I", raw[value:value + 4])
        out += raw[start:value] + b"<masked>"
        start = value + 4 + length
    return bytes(out + raw[start:])


def _mask_offsets(raw: bytes) -> bytes:
    """``raw`` with each grid's three file offsets (after its name, tree type and instance
    parent's name) masked: they move with the length of the masked strings."""
    tree = struct.pack("<I", len(_TREE)) + _TREE
    out, start = bytearray(), 0
    while (at := raw.find(tree, start)) >= 0:
        parent = at + len(tree)
        (length,) = struct.unpack("<I", raw[parent:parent + 4])
        offsets = parent + 4 + length
        out += raw[start:offsets] + b"<offsets>"
        start = offsets + 24
    return bytes(out + raw[start:])


_VERSIONS = slice(8, 16)  # the file format and library versions of the OpenVDB that wrote it


def normalised_vdb(path: Path) -> bytes:
    """The bytes of a ``.vdb`` with its versions, UUID, source URL, haarvol version and grid offsets masked."""
    raw = bytearray(path.read_bytes())
    raw[_VERSIONS] = b"-" * (_VERSIONS.stop - _VERSIONS.start)
    raw[_UUID] = b"-" * (_UUID.stop - _UUID.start)
    return _mask_offsets(_mask_string(_mask_string(bytes(raw), "source"), "haarvol_version"))


if __name__ == "__main__":
    legacy_outputs(Path(sys.argv[1]))

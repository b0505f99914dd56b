"""Write samples/data/colin27_t1.vols (+ .hdr with its spacing) from the NIfTI sample.

The thesis' own format, so the main job exercises the VOL reader on a real scan:
    python samples/make_vol_sample.py
"""

from __future__ import annotations

from pathlib import Path

from haarvol.io import open_volume
from haarvol.io.sources.vol import create_vol

DATA = Path(__file__).resolve().parent / "data"


def main() -> None:
    source = open_volume(DATA / "colin27_t1.nii.gz")
    target = DATA / "colin27_t1.vols"
    with create_vol(target, source.shape, spacing=source.spacing) as writer:
        writer.write_box((0, 0, 0), source[...])
    print(f"wrote {target} and {target.with_suffix('.hdr')}: shape {source.shape}, spacing {source.spacing}")


if __name__ == "__main__":
    main()

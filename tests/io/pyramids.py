"""Pyramids written by their reference writers, for the tests of haarvol's readers of them:
ngff-zarr (OME-Zarr 0.4 and 0.5) and CloudVolume (Neuroglancer precomputed)."""

from __future__ import annotations

from pathlib import Path

import cloudvolume
import ngff_zarr
import numpy as np


def ngff(path: Path, data: np.ndarray, version: str, *, scale: dict[str, float] | None = None,
         translation: dict[str, float] | None = None, units: dict[str, str] | None = None,
         chunks: int | tuple[int, ...] = 4, levels: int = 1) -> Path:
    """``data`` (z, y, x) written by ngff-zarr as an OME-Zarr of ``levels`` levels (ngff-zarr fails
    to downsample an odd shape of anisotropic voxels: more levels only where it can)."""
    image = ngff_zarr.to_ngff_image(data, dims=["z", "y", "x"], scale=scale, translation=translation,
                                    axes_units=units)
    factors = [2**k for k in range(1, levels)]
    ngff_zarr.to_ngff_zarr(path, ngff_zarr.to_multiscales(image, scale_factors=factors, chunks=chunks),
                           version=version)
    return path


def cloud_volume(path: Path, data: np.ndarray, *, compress: str | bool,
                 resolution: tuple[float, float, float] = (1, 1, 1), voxel_offset: tuple[int, int, int] = (0, 0, 0),
                 chunk: tuple[int, int, int] = (4, 4, 4)) -> Path:
    """``data`` (z, y, x[, c]) written by CloudVolume as a precomputed volume in ``path``
    (``resolution`` in nm, ``voxel_offset`` and ``chunk`` in neuroglancer's x, y, z order;
    ``compress="gzip"`` gzips the chunk files, named with ``.gz``)."""
    volume = data if data.ndim == 4 else data[..., None]
    xyzc = np.asfortranarray(volume.transpose(2, 1, 0, 3))
    info = cloudvolume.CloudVolume.create_new_info(
        num_channels=xyzc.shape[3], layer_type="image", data_type=str(data.dtype), encoding="raw",
        resolution=list(resolution), voxel_offset=list(voxel_offset), chunk_size=list(chunk),
        volume_size=list(xyzc.shape[:3]))
    written = cloudvolume.CloudVolume(path.as_uri(), info=info, compress=compress, progress=False)
    written.commit_info()
    written[tuple(slice(o, o + n) for o, n in zip(voxel_offset, xyzc.shape[:3]))] = xyzc
    return path

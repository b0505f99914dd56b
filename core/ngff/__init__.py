"""The OME-Zarr view: takes an open store, gives its levels as a read-only OME-Zarr 0.5
multiscale image on Zarr v3 (``view``: keys and bytes, computed on demand), a zarr-python
``Store`` of it (``zarr_store``); ``haarvol serve`` serves it under ``/ngff/``."""

"""Readers and writers of volume files: takes a path, gives a lazy :class:`VolumeSource`;
one module per format, all declared in :mod:`haarvol.io.sources.formats`."""

"""The one table of volume formats, and opening any source by path through it.

Every format haarvol reads is a :class:`~haarvol.io.sources.base.Format` that its module
declares as ``FORMAT``; the table lists them in lookup order, and :func:`register_format`
adds one from outside. :func:`open_source` (so ``open_volume``, ``encode`` and every
command that takes a volume), :func:`haarvol.io.sources.writers.create_writer` (so
``convert`` and ``decode -o``), the command-line help and the "unknown format" errors all
read the table: a new format is its module's ``FORMAT`` and one line here (or one
:func:`register_format` call outside haarvol).

Lookup: the first format in table order whose ``detect`` claims the path; failing that,
for an existing path, the format with the longest suffix that ends its name. DICOM claims
every folder that no format before it claims. A source with ``://`` (``zarr://https://...``)
reaches its format's ``open`` as the string given, other sources as a Path. Format modules
are light to import; their backends (pydicom, OpenImageIO) are imported only when a file is
opened.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import overload

from haarvol.errors import FormatError, InvalidInputError
from haarvol.io.sources import dicom, hdr, nifti, npy, ome_zarr, phantom, precomputed, slices, tiff, vol
from haarvol.io.sources.base import Format, ReaderOption
from haarvol.volume.source import VolumeProxy, VolumeSource

__all__ = ["READ_FORMATS", "FormatLabels", "register_format", "unregister_format", "formats", "find_format",
           "by_suffix", "open_source", "open_volume"]

_TABLE: list[Format] = []


def register_format(fmt: Format) -> Format:
    """Add ``fmt`` at the end of the table; its name and suffixes must not be taken."""
    for known in _TABLE:
        if known.name == fmt.name:
            raise InvalidInputError(f"format {fmt.name!r} is already registered ({known.label})")
        taken = sorted(set(known.suffixes) & set(fmt.suffixes))
        if taken:
            raise InvalidInputError(f"format {fmt.name!r}: suffix(es) {', '.join(taken)} already belong to "
                                    f"format {known.name!r}")
    _TABLE.append(fmt)
    return fmt


def unregister_format(name: str) -> Format:
    """Remove the format called ``name`` from the table and return it."""
    for fmt in _TABLE:
        if fmt.name == name:
            _TABLE.remove(fmt)
            return fmt
    raise InvalidInputError(f"no format {name!r} is registered; the formats are "
                            + ", ".join(f.name for f in _TABLE))


def formats() -> tuple[Format, ...]:
    """The table, in lookup order."""
    return tuple(_TABLE)


class FormatLabels(Sequence[str]):
    """The labels of the registered formats (of those with a writer, ``writable``), read
    from the table at every use, so that a format registered later is listed too."""

    def __init__(self, *, writable: bool) -> None:
        self._writable = writable

    def _labels(self) -> tuple[str, ...]:
        if self._writable:
            return tuple(f.write_label for f in _TABLE if f.writer is not None)
        return tuple(f.label for f in _TABLE)

    @overload
    def __getitem__(self, index: int) -> str: ...

    @overload
    def __getitem__(self, index: slice) -> tuple[str, ...]: ...

    def __getitem__(self, index: int | slice) -> str | tuple[str, ...]:
        return self._labels()[index]

    def __len__(self) -> int:
        return len(self._labels())

    def __repr__(self) -> str:
        return repr(self._labels())

    def as_help(self) -> str:
        """The labels as one line of command-line help (``%`` escaped: argparse formats help with it)."""
        return "; ".join(self._labels()).replace("%", "%%")


READ_FORMATS = FormatLabels(writable=False)


def by_suffix(path: Path, *, writable: bool = False) -> Format | None:
    """The format whose suffix (a suffix its writer writes, ``writable``) is the longest
    that ends ``path``'s name, or None."""
    matches = [(len(suffix), fmt) for fmt in _TABLE
               if (suffix := fmt.suffix_of(path, fmt.writes if writable else fmt.suffixes))]
    return max(matches, key=lambda match: match[0])[1] if matches else None


def find_format(source: str | Path) -> Format:
    """The format that reads ``source`` (see the module docs for the order)."""
    path = Path(source)
    for fmt in _TABLE:
        if fmt.detect is not None and fmt.detect(path):
            return fmt
    if not path.exists():
        raise FormatError(f"{path}: no such file or folder")
    found = by_suffix(path)
    if found is None:
        raise FormatError(f"{path}: unknown volume format; haarvol reads: " + "; ".join(READ_FORMATS))
    return found


def open_source(source: str | Path, *, budget: int | None = None, **options: ReaderOption | None) -> VolumeSource:
    """The :class:`VolumeSource` for a path (or ``phantom:N``), opened by its format.

    ``options`` are reader options (``series=`` for DICOM), passed to formats that list them
    in :attr:`Format.options` and refused by the others; an option given as None is not given.
    """
    fmt = find_format(source)
    given = {name: value for name, value in options.items() if value is not None}
    refused = sorted(set(given) - set(fmt.options))
    if refused:
        takes = f"; it takes {', '.join(fmt.options)}" if fmt.options else ""
        raise InvalidInputError(f"{source}: the {fmt.name} reader takes no option {', '.join(refused)}{takes}")
    # a URL as given (zarr://https://...): a Path would collapse its "//"
    return fmt.open(source if isinstance(source, str) and "://" in source else Path(source), budget, **given)


def open_volume(source: str | Path, *, budget: int | None = None, **options: ReaderOption | None) -> VolumeProxy:
    """Open any supported source lazily; slicing the proxy reads only what it needs
    (``options``: reader options, as :func:`open_source` takes them)."""
    return VolumeProxy(open_source(source, budget=budget, **options))


# phantom:N before any folder; the pyramids (zarr://, precomputed://, their folders) before the slices' folders;
# DICOM, which claims every folder, last
for _built_in in (vol.FORMAT, hdr.FORMAT, nifti.FORMAT, npy.FORMAT, tiff.FORMAT, phantom.FORMAT, ome_zarr.FORMAT,
                  precomputed.FORMAT, slices.FORMAT, dicom.FORMAT):
    register_format(_built_in)

"""Open a regular file inside a folder so that the file opened is the file checked.

Each name is opened relative to the descriptor of the folder before it, with ``O_NOFOLLOW``:
a symlink anywhere on the way, one swapped in after any check included, makes the open
fail instead of leading elsewhere, so no path is ever resolved twice. Symlinks are
therefore never followed, not even those pointing inside the folder (a store haarvol
writes has none).
"""

from __future__ import annotations

import errno
import os
import stat
from collections.abc import Sequence

from haarvol.errors import InvalidInputError

__all__ = ["open_inside"]

_FOLDER_FLAGS = os.O_RDONLY | os.O_DIRECTORY | os.O_NOFOLLOW
# O_NONBLOCK: opening a FIFO for reading would otherwise wait for a writer; a regular file ignores it
_FILE_FLAGS = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK


def open_inside(root: str, names: Sequence[str]) -> tuple[int, os.stat_result]:
    """A read-only descriptor of the regular file ``root/names[0]/.../names[-1]``, and its ``fstat``.

    ``names`` are single path components (no ``/``, NUL, ``.``, ``..`` nor empty ones). Raises
    ``IsADirectoryError`` for a folder, ``OSError`` (``ELOOP`` or ``ENOTDIR``) for a symlink
    on the way, ``FileNotFoundError`` for a missing name and ``OSError`` (``EINVAL``) for
    anything but a regular file (a FIFO, a socket, a device); the caller closes the descriptor.
    """
    if not names or any(name in ("", ".", "..") or "/" in name or "\0" in name for name in names):
        raise InvalidInputError(f"{'/'.join(names)!r}: expected path components, found none or an empty, '.', "
                                "'..' one or one with '/' or NUL")
    folder = os.open(root, os.O_RDONLY | os.O_DIRECTORY)
    try:
        for name in names[:-1]:
            inner = os.open(name, _FOLDER_FLAGS, dir_fd=folder)
            os.close(folder)
            folder = inner
        fd = os.open(names[-1], _FILE_FLAGS, dir_fd=folder)
    finally:
        os.close(folder)
    found = os.fstat(fd)
    mode = found.st_mode
    if stat.S_ISREG(mode):
        return fd, found
    os.close(fd)
    path = os.path.join(root, *names)
    if stat.S_ISDIR(mode):
        raise IsADirectoryError(errno.EISDIR, "a folder, not a file", path)
    raise OSError(errno.EINVAL, f"not a regular file (mode {stat.filemode(mode)})", path)

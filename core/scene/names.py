"""Names of level files that are never reused for other content."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence


def region_key(source: str, lo: Sequence[int], hi: Sequence[int], *extra: object) -> str:
    """A short hash of what decides a level file's content: the store, the region and
    anything else given (the brick size...). Same key, same voxels."""
    text = "|".join([str(source), ",".join(map(str, lo)), ",".join(map(str, hi))] + [str(e) for e in extra])
    return hashlib.sha1(text.encode()).hexdigest()[:10]


def level_file_stem(name: str, key: str, brick: int = 0, bricks: int = 1) -> str:
    """The stem :func:`haarvol.io.exports.openvdb.level_file_name` numbers per level:
    ``name_key`` (``name_key_b003`` for one of several bricks). With the level's
    sequence number appended, a file name means one content only, so Blender, which
    never reloads a file rewritten in place, always sees the level it is given."""
    safe = "".join(c if c.isalnum() or c in "-." else "_" for c in name).strip("._") or "volume"
    stem = f"{safe}_{key}"
    return stem if bricks <= 1 else f"{stem}_b{brick:03d}"

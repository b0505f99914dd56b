"""The codecs a store may name, by name: built-ins register here when
:mod:`haarvol.codecs` is imported, and so can a codec from outside haarvol."""

from __future__ import annotations

from typing import Any

from haarvol.errors import FormatError

_CODECS: dict[str, Any] = {}


def register_codec(codec_class: Any) -> Any:
    """Register ``codec_class`` under its ``name``; usable as a class decorator."""
    _CODECS[codec_class.name] = codec_class
    return codec_class


def codec_from_dict(data: Any) -> Any:
    """The codec a store's metadata names, built from its parameters."""
    name = data.get("name") if isinstance(data, dict) else None
    codec_class = _CODECS.get(name) if isinstance(name, str) else None
    if codec_class is None:
        raise FormatError(f"codec {data!r}: expected name {' or '.join(map(repr, _CODECS))}")
    return codec_class.from_dict(data)

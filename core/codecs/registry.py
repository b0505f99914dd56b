"""The codecs and value transforms a store may name, by name: the built-ins register here
when :mod:`haarvol.codecs` is imported (importing this module imports that package
first), and so can a codec from outside haarvol. The metadata parser, the reader's
check of each array's codec chain, its decoding and ``haarvol encode --codec`` all
look codecs up here, so a registered codec needs nothing else."""

from __future__ import annotations

from typing import Any, Generic, TypeVar

from haarvol.codecs.base import Codec, ValueTransform
from haarvol.errors import FormatError, InvalidInputError

__all__ = ["codec_classes", "codec_for_chain", "codec_for_cli", "codec_from_dict", "codec_names", "register_codec",
           "register_transform", "transform_classes", "transform_from_dict", "unregister_codec",
           "unregister_transform"]

T = TypeVar("T", Codec, ValueTransform)


class _Table(Generic[T]):
    """The registered classes of one metadata field, by name."""

    def __init__(self, field: str, kind: type) -> None:  # type, not type[T]: T is abstract
        self.field = field
        self.kind = kind
        self.classes: dict[str, type[T]] = {}

    def check(self, cls: type[T]) -> None:
        """Refuse what is not a ``kind`` or takes another class's name."""
        if not (isinstance(cls, type) and issubclass(cls, self.kind)):
            raise InvalidInputError(f"{cls!r} is not a subclass of {self.kind.__qualname__}")
        taken = self.classes.get(cls.name)
        if taken is not None and taken is not cls:
            raise InvalidInputError(f"{self.field} name {cls.name!r} is taken by {taken.__qualname__}")

    def register(self, cls: type[T]) -> None:
        self.check(cls)
        self.classes[cls.name] = cls

    def unregister(self, cls: type[T]) -> None:
        if self.classes.get(cls.name) is cls:
            del self.classes[cls.name]

    def from_dict(self, data: Any) -> T:
        name = data.get("name") if isinstance(data, dict) else None
        cls = self.classes.get(name) if isinstance(name, str) else None
        if cls is None:
            raise FormatError(f"field {self.field} {data!r}: expected name {' or '.join(map(repr, self.classes))}")
        return cls.from_dict(data)


_CODECS: _Table[Codec] = _Table("codec", Codec)
_TRANSFORMS: _Table[ValueTransform] = _Table("quantizer", ValueTransform)


def register_codec(codec_class: type[Codec]) -> type[Codec]:
    """Register ``codec_class`` under its ``name``, ``cli_name`` and ``zarr_chain``, each
    unused by another codec; usable as a class decorator."""
    _CODECS.check(codec_class)
    for other in _CODECS.classes.values():
        if other is not codec_class and other.cli_name == codec_class.cli_name:
            raise InvalidInputError(f"--codec {codec_class.cli_name!r} is taken by {other.__qualname__}")
        if other is not codec_class and other.zarr_chain == codec_class.zarr_chain:
            raise InvalidInputError(f"codec chain {list(codec_class.zarr_chain)} is taken by {other.__qualname__}")
    if codec_class.zarr_chain[-1:] != ("crc32c",):
        raise InvalidInputError(f"codec {codec_class.name!r}: its zarr chain {list(codec_class.zarr_chain)} must "
                                "end with crc32c (the reader checks every chunk's checksum)")
    _CODECS.register(codec_class)
    return codec_class


def unregister_codec(codec_class: type[Codec]) -> None:
    """Forget ``codec_class`` (a codec registered from outside, e.g. by a test)."""
    _CODECS.unregister(codec_class)


def codec_from_dict(data: Any) -> Codec:
    """The codec a store's group metadata names, built from its parameters."""
    return _CODECS.from_dict(data)


def codec_classes() -> list[type[Codec]]:
    """Every registered codec, in the order they registered."""
    return list(_CODECS.classes.values())


def codec_names() -> list[str]:
    """The ``haarvol encode --codec`` choices."""
    return [cls.cli_name for cls in codec_classes()]


def codec_for_cli(cli_name: str) -> Codec:
    """The codec ``--codec cli_name`` writes, with its default parameters."""
    for cls in codec_classes():
        if cls.cli_name == cli_name:
            return cls()
    raise InvalidInputError(f"--codec {cli_name!r}: expected one of {', '.join(codec_names())}")


def codec_for_chain(codecs: Any, where: str) -> Codec:
    """The codec that decodes an array's chunks, from the ``codecs`` of its ``zarr.json``;
    a :class:`FormatError` naming ``where`` for a chain no registered codec writes."""
    names = tuple(c.get("name") if isinstance(c, dict) else None for c in codecs)
    for cls in codec_classes():
        if names == cls.zarr_chain:
            return cls.from_chain(codecs, where)
    expected = " or ".join(", ".join(cls.zarr_chain) for cls in codec_classes())
    raise FormatError(f"{where}: field codecs: expected {expected}, found {list(names)}")


def register_transform(transform_class: type[ValueTransform]) -> type[ValueTransform]:
    """Register a lossy store's value transform under its ``name``; usable as a class decorator."""
    _TRANSFORMS.register(transform_class)
    return transform_class


def unregister_transform(transform_class: type[ValueTransform]) -> None:
    """Forget ``transform_class``."""
    _TRANSFORMS.unregister(transform_class)


def transform_classes() -> list[type[ValueTransform]]:
    """Every registered value transform, in the order they registered."""
    return list(_TRANSFORMS.classes.values())


def transform_from_dict(data: Any) -> ValueTransform:
    """The value transform a lossy store's ``quantizer`` field names, built from its parameters."""
    return _TRANSFORMS.from_dict(data)

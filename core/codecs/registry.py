"""TODO docstring."""

from __future__ import annotations

from __future__ import annotations
import http.client
import itertools
import json
import math
import random
import threading
import time
import urllib.parse
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence, TypeVar
import numpy as np
from .coefcodec import CODEC_NAME, CoefCodec, decode_chunk
from .errors import FormatError, InvalidInputError, MissingDependencyError, NetworkError
from .plan import Plan, plan
from .quantize import Quantizer


def refuse_unknown_parameters(data: dict[str, Any], known: Sequence[str]) -> None:
    """A codec parameter this haarvol does not know may change the bit stream (as
    ``predict`` did): refuse the store rather than read it wrong."""
    unknown = sorted(set(data) - {"name", *known})
    if unknown:
        raise FormatError(f"codec {data!r}: field(s) {', '.join(unknown)} unknown to this haarvol (it knows "
                          f"{', '.join(known)}); the store was written by a newer version: upgrade haarvol")


def codec_from_dict(data: Any) -> StoreCodec | CoefCodec:
    """The codec a store's metadata names: ``blosc+crc32c`` (every store before
    ``haarvol-coef`` existed) or ``haarvol-coef``."""
    name = data.get("name") if isinstance(data, dict) else None
    if name == CODEC_NAME:
        return CoefCodec.from_dict(data)
    if name == "blosc+crc32c":
        return StoreCodec.from_dict(data)
    raise FormatError(f"codec {data!r}: expected name 'blosc+crc32c' or {CODEC_NAME!r}")

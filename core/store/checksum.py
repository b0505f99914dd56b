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


def _crc32c(data: bytes) -> int:
    try:
        import google_crc32c

        return google_crc32c.value(data)
    except ImportError:
        import crc32c

        return crc32c.crc32c(data)

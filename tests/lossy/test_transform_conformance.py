"""Every registered value transform (a lossy store's ``quantizer`` field) meets the same
contract: its metadata round-trips through JSON and the registry, a parameter it does
not know is refused, and every value it maps and maps back is within its stated bound
(errors measured without the transform's arithmetic: ``tests/lossy/conftest.py``)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from haarvol.codecs.base import ValueTransform
from haarvol.codecs.registry import transform_classes, transform_from_dict
from haarvol.errors import FormatError

from .conftest import assert_float_within, max_int_error

TRANSFORMS = transform_classes()
DTYPES = ["u1", "i1", "u2", "i2", "u4", "i4", "u8", "i8", "f2", "f4", "f8"]
BOUND = 3.0


@pytest.fixture(params=TRANSFORMS, ids=[t.name for t in TRANSFORMS])
def transform_class(request: pytest.FixtureRequest) -> type[ValueTransform]:
    cls: type[ValueTransform] = request.param
    return cls


def sample(dtype: str) -> np.ndarray:
    """A brick's worth of values: the dtype's edges (integers) or the non-finite values,
    signed zeros and a subnormal (floats), then noise."""
    rng = np.random.default_rng(np.dtype(dtype).num)
    dt = np.dtype(dtype)
    if dt.kind == "f":
        special = np.array([np.inf, -np.inf, np.nan, -np.nan, 0.0, -0.0, np.finfo(dt).smallest_subnormal], dt)
        noise = rng.normal(0.0, 50.0, 6 * 7 * 8 - special.size).astype(dt)
    else:
        info = np.iinfo(dt)
        special = np.array([info.min, info.min + 1, info.max - 1, info.max, 0], dt)
        noise = rng.integers(info.min, info.max, 6 * 7 * 8 - special.size, dtype=dt, endpoint=True)
    return np.concatenate([special, noise]).reshape(6, 7, 8)


def value_range(data: np.ndarray) -> tuple[float, float]:
    """The finite minimum and maximum, as the encoder measures them."""
    finite = data[np.isfinite(data)] if data.dtype.kind == "f" else data
    return float(finite.min()), float(finite.max())


def transform_for(cls: type[ValueTransform], dtype: str) -> ValueTransform:
    found = cls.for_source(dtype, BOUND, value_range(sample(dtype)))
    assert found is not None, f"{cls.name}: no transform for {dtype} within {BOUND}"
    return found


@pytest.mark.parametrize("dtype", DTYPES)
def test_the_metadata_round_trips_through_json_and_the_registry(transform_class: type[ValueTransform],
                                                                dtype: str) -> None:
    transform = transform_for(transform_class, dtype)
    data = json.loads(json.dumps(transform.to_dict()))
    assert data["name"] == transform_class.name
    assert transform_from_dict(data) == transform and transform_class.from_dict(data) == transform
    counted = transform.with_exceptions(7)
    assert counted.exceptions == 7 and transform_from_dict(counted.to_dict()) == counted
    assert (transform.source_dtype, transform.max_error) == (np.dtype(dtype), BOUND)
    assert transform.describe()


def test_a_parameter_it_does_not_know_is_refused(transform_class: type[ValueTransform]) -> None:
    """An unknown parameter may change the values read back: refuse the store, not ignore it."""
    data = transform_for(transform_class, "i2").to_dict()
    with pytest.raises(FormatError, match="future_parameter unknown to this haarvol"):
        transform_from_dict({**data, "future_parameter": 1})
    with pytest.raises(FormatError, match="quantizer"):
        transform_class.from_dict({**data, "name": "not-" + transform_class.name})


def test_a_bound_below_the_resolution_is_the_exact_store(transform_class: type[ValueTransform]) -> None:
    assert transform_class.for_source("u2", 0.0) is None
    assert transform_class.for_source("f4", 0.0) is None


@pytest.mark.parametrize("dtype", DTYPES)
def test_every_value_comes_back_within_the_bound(transform_class: type[ValueTransform], dtype: str) -> None:
    data = sample(dtype)
    transform = transform_for(transform_class, dtype)
    indices, positions, bits = transform.quantize(data)
    assert indices.dtype == transform.index_dtype and indices.shape == data.shape
    transform.check_exceptions(positions.size, data.size, "sample")  # few enough to store exactly
    restored = transform.reconstruct(indices, positions, bits)
    assert restored.dtype == transform.source_dtype and restored.shape == data.shape
    if data.dtype.kind == "f":
        assert_float_within(data, restored, transform.max_error)
    else:
        assert max_int_error(data, restored) <= transform.max_error
    # the dequantised indices alone (a coarse level's reading) are in the source dtype
    assert transform.dequantize(indices).dtype == transform.source_dtype

import io

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from proto.npy import NpyError, parse_npy


def npy(array, **kw) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, array, **kw)
    return buf.getvalue()


@given(
    hnp.arrays(
        dtype=st.sampled_from([np.float64, np.float32, np.int32, np.uint8, np.bool_]),
        shape=hnp.array_shapes(min_dims=0, max_dims=4, max_side=5),
    )
)
@settings(max_examples=100, deadline=None)
def test_round_trip(array):
    back = parse_npy(npy(array))
    assert back.dtype == array.dtype and back.shape == array.shape
    np.testing.assert_array_equal(back, array)


def test_fortran_order_is_honoured():
    a = np.asfortranarray(np.arange(12.0).reshape(3, 4))
    np.testing.assert_array_equal(parse_npy(npy(a)), a)


def test_header_claiming_a_huge_shape_is_refused_without_allocating():
    header = npy(np.zeros(1))
    forged = header.replace(b"(1,)", b"(100000000000,)")
    with pytest.raises(NpyError, match="does not match shape"):
        parse_npy(forged)


def test_object_and_big_endian_arrays_are_refused():
    with pytest.raises(NpyError, match=r"dtype \|O holds Python objects \(a pickle\)"):
        parse_npy(npy(np.array([None, 1], dtype=object), allow_pickle=True))
    with pytest.raises(NpyError, match="dtype >f8 is not allowed"):
        parse_npy(npy(np.zeros(3, dtype=">f8")))


@given(st.binary(max_size=300))
@settings(max_examples=300, deadline=None)
def test_random_bytes_raise_only_npy_error(data):
    with pytest.raises(NpyError):
        parse_npy(b"\x93NUMPY" + data)

"""`channel_mean`: bitwise numpy's float32 channel mean for every stored type and channel count."""

import numpy as np
import pytest

from peeropt._io.grey import channel_mean


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32, np.float64])
@pytest.mark.parametrize("channels", [1, 2, 3, 4, 7, 9])
def test_channel_mean_is_numpys_float32_mean_bit_for_bit(dtype, channels):
    rng = np.random.default_rng(channels)
    shape = (37, 53, channels)  # asymmetric: rows and columns cannot swap
    if np.issubdtype(dtype, np.integer):
        x = rng.integers(0, np.iinfo(dtype).max, shape, endpoint=True).astype(dtype)
    else:
        x = (rng.normal(size=shape) * 1e3 + 1e4).astype(dtype)  # large offsets: float32 rounding at every add
    got = channel_mean(x)
    want = x.mean(axis=-1, dtype=np.float32)
    assert got.dtype == np.float32 and got.shape == shape[:-1]
    np.testing.assert_array_equal(got, want)


def test_channel_mean_of_strided_and_stacked_inputs():
    x = np.random.default_rng(0).integers(0, 256, (3, 20, 30, 3)).astype(np.uint8)
    for view in (x, x[:, ::2, 1::3], x.reshape(3, -1, 3)[:, ::7]):
        np.testing.assert_array_equal(channel_mean(view), view.mean(axis=-1, dtype=np.float32))
    assert channel_mean(x[0]).flags.writeable  # a new array, not a view of the input
    np.testing.assert_array_equal(channel_mean(x[..., :1]), x[..., 0].astype(np.float32))

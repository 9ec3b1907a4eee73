"""zframe.plane's small geometric helpers."""
import numpy as np

from zframe.plane import cross3


def test_cross3_is_numpy_cross_bit_for_bit():
    rng = np.random.default_rng(7)
    for _ in range(2000):
        a, b = rng.standard_normal(3) * 10.0 ** rng.integers(-6, 6), rng.standard_normal(3)
        assert np.array_equal(cross3(a, b), np.cross(a, b))
    assert np.array_equal(cross3([1, 2, 3], [4, 5, 6]), np.cross([1.0, 2, 3], [4.0, 5, 6]))

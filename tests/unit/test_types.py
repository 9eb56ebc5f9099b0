import numpy as np

from companion.types import SparsePoints


def _pts(n: int, source: str, z0: float) -> SparsePoints:
    return SparsePoints(1.0, np.zeros((n, 2)), z0 + np.arange(n, dtype=float), np.full(n, 0.1), source)


def test_sparse_points_concat_keeps_order_stamp_and_names_both_sources():
    a, b = _pts(2, "ekf", 1.0), _pts(3, "prior", 10.0)
    c = a.concat(b)
    assert len(c) == 5 and c.stamp_s == 1.0 and c.source == "ekf+prior"
    np.testing.assert_array_equal(c.depth_m, [1.0, 2.0, 10.0, 11.0, 12.0])
    assert _pts(0, "ekf", 0.0).concat(b) is b  # nothing to add to: the other set itself

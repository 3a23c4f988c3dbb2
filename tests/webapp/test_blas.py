from __future__ import annotations

import pytest

from webapp.blas import blas_threads, set_blas_threads


def test_blas_thread_limit_round_trips():
    before = blas_threads()
    if before is None:
        pytest.skip("numpy does not use OpenBLAS here")
    try:
        assert set_blas_threads(1) and blas_threads() == 1
    finally:
        set_blas_threads(before)
    assert blas_threads() == before
    with pytest.raises(ValueError):
        set_blas_threads(0)

"""Fixtures shared by several test files."""

import pytest
from threadpoolctl import threadpool_limits


@pytest.fixture(scope="module")
def one_blas_thread():
    """One BLAS thread, as the client's CLI sets: numpy is imported before the module under
    test, so its pools have their default size (a 2x2 solve took ~50 ms with the default
    threads on 2 busy cores)."""
    with threadpool_limits(1, user_api="blas"):
        yield

"""apps.blas: the OpenBLAS thread count set at run time, and restored."""
import numpy as np
import pytest

from tva_ros.apps.blas import blas_threads, limit_blas_threads


def test_limit_sets_and_restores_the_count():
    before = blas_threads()
    if before is None:
        pytest.skip('numpy is not linked against an OpenBLAS found by apps.blas')
    with limit_blas_threads(1) as n:
        assert n == 1
        assert blas_threads() == 1
    assert blas_threads() == before


def test_restored_after_an_error():
    before = blas_threads()
    with pytest.raises(RuntimeError):
        with limit_blas_threads(1):
            raise RuntimeError('inside')
    assert blas_threads() == before


def test_products_do_not_depend_on_the_thread_count():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(600, 300)), rng.normal(size=(300, 400))
    many = a @ b
    with limit_blas_threads(1):
        one = a @ b
    np.testing.assert_allclose(one, many, rtol=1e-12, atol=1e-12)
    # and against a product that does not go through BLAS (einsum's own loop)
    np.testing.assert_allclose(one, np.einsum('ij,jk->ik', a, b, optimize=False), rtol=1e-10, atol=1e-10)


def test_bad_count_is_refused():
    with pytest.raises(ValueError, match='at least 1'):
        with limit_blas_threads(0):
            pass

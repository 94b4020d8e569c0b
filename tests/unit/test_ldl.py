"""QuasiDefiniteLDL (decision T9): the fixed-pattern L D L^T against dense solves, its inertia and its refusals."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sps

from rti_tube.qp.ldl import QuasiDefiniteLDL, _minimum_degree, symmetric_matvec


def _kkt(rng: np.random.Generator, n: int, m: int, density: float) -> sps.csc_matrix:
    """``[[H, B^T], [B, -C]]`` with H, C positive definite (sparse H: a banded part plus a random one)."""
    M = sps.random(n, n, density=density, random_state=rng)
    H = (M @ M.T + sps.diags(rng.uniform(0.5, 2.0, n)) + sps.diags(0.1 * np.ones(n - 1), 1)
         + sps.diags(0.1 * np.ones(n - 1), -1))
    B = sps.random(m, n, density=2 * density, random_state=rng)
    C = sps.diags(rng.uniform(1e-3, 1.0, m))
    return sps.bmat([[H, B.T], [B, -C]], format="csc")


def _values(ldl: QuasiDefiniteLDL, K: sps.spmatrix) -> np.ndarray:
    """The upper-triangle values of K in the order of ``ldl.upper``."""
    U = ldl.upper
    Kd = sps.csc_matrix(K).toarray()
    cols = np.repeat(np.arange(U.shape[0]), np.diff(U.indptr))
    return Kd[U.indices, cols]


@pytest.mark.parametrize("n, m, density", [(30, 20, 0.1), (120, 80, 0.03), (200, 150, 0.01)])
def test_solves_agree_with_dense_and_the_inertia_is_n_positive(rng, n, m, density) -> None:
    K = _kkt(rng, n, m, density)
    ldl = QuasiDefiniteLDL(K)
    assert ldl.ordering in ("natural", "rcm", "minimum degree") and ldl.nnz_L > 0
    assert ldl.factor(_values(ldl, K))
    assert ldl.positive == n                       # quasi-definite: n positive and m negative pivots
    b = rng.standard_normal(n + m)
    x = np.empty_like(b)
    ldl.solve(b, x)
    np.testing.assert_allclose(x, np.linalg.solve(K.toarray(), b), rtol=1e-9, atol=1e-11)
    # new values on the same pattern: one more numeric factorization, no new symbolic work
    K2 = K.copy()
    K2.data *= rng.uniform(0.5, 1.5, K2.data.shape)
    K2 = (K2 + K2.T) * 0.5
    assert ldl.factor(_values(ldl, K2))
    ldl.solve(b, x)
    np.testing.assert_allclose(x, np.linalg.solve(K2.toarray(), b), rtol=1e-8, atol=1e-10)


def test_matvec_of_the_upper_triangle_is_the_symmetric_product(rng) -> None:
    K = _kkt(rng, 40, 25, 0.1)
    ldl = QuasiDefiniteLDL(K)
    v = _values(ldl, K)
    x = rng.standard_normal(65)
    y = np.empty(65)
    symmetric_matvec(ldl.upper.indptr.astype(np.int64), ldl.upper.indices.astype(np.int64), v, x, y)
    np.testing.assert_allclose(y, K @ x, rtol=1e-13, atol=1e-13)


def test_a_zero_pivot_is_refused() -> None:
    K = sps.csc_matrix(np.array([[0.0, 1.0], [1.0, 0.0]]))   # indefinite, zero diagonal: no LDL without pivoting
    ldl = QuasiDefiniteLDL(K)
    assert not ldl.factor(_values(ldl, K)) and ldl.positive == -1


def test_minimum_degree_is_a_permutation_and_beats_the_natural_order_on_an_arrow(rng) -> None:
    n = 60
    A = sps.lil_matrix((n, n))
    A.setdiag(1.0)
    A[0, :] = 1.0
    A[:, 0] = 1.0          # an arrow pointing at node 0: eliminated first, it fills everything
    S = sps.csc_matrix(A)
    perm = _minimum_degree(S)
    assert sorted(perm.tolist()) == list(range(n))
    assert perm.tolist().index(0) >= n - 2      # the hub goes last (or next to last, a tie at degree 1)
    ldl = QuasiDefiniteLDL(S)
    assert ldl.ordering != "natural" and ldl.nnz_L == n - 1


def test_a_non_square_pattern_is_refused() -> None:
    with pytest.raises(ValueError, match="square"):
        QuasiDefiniteLDL(sps.csc_matrix(np.ones((2, 3))))


def test_explicit_zeros_stay_in_the_pattern_and_values_must_match_it() -> None:
    K = sps.csc_matrix((np.array([2.0, 0.0, 0.0, -1.0]), (np.array([0, 1, 0, 1]), np.array([0, 0, 1, 1]))), shape=(2, 2))
    ldl = QuasiDefiniteLDL(K)
    assert ldl.upper.nnz == 3                      # (0,0), (0,1) and (1,1): the stored zero is a reserved entry
    with pytest.raises(ValueError, match="3 entries"):
        ldl.factor(np.ones(2))

"""Closed-form tabulation of P1/P2 simplex bases equals basix; anything else is basix's."""

import basix
import basix.ufl
import numpy as np
import pytest

from mpic_fenicsx.quadrature.tabulate import _verified, tabulate


def _points(tdim: int, n: int = 500) -> np.ndarray:
    X = np.random.default_rng(3).random((n, tdim))
    return X / (1.0 + X.sum(axis=1, keepdims=True))


@pytest.mark.parametrize("cell,tdim", [("interval", 1), ("triangle", 2), ("tetrahedron", 3)])
@pytest.mark.parametrize("degree", [1, 2])
@pytest.mark.parametrize("discontinuous", [False, True])
@pytest.mark.parametrize("order", [0, 1, 2])
def test_closed_form_equals_basix(cell, tdim, degree, discontinuous, order):
    e = basix.ufl.element("Lagrange", cell, degree, discontinuous=discontinuous)
    X = _points(tdim)
    assert _verified(e, order) == (tdim, degree)  # the closed form is used
    got, want = tabulate(e, order, X), e.tabulate(order, X)
    assert got.shape == want.shape
    assert np.abs(got - want).max() < 1e-14 * max(1.0, np.abs(want).max())


@pytest.mark.parametrize(
    "element",
    [
        basix.ufl.element("Lagrange", "triangle", 3),
        basix.ufl.element("Lagrange", "quadrilateral", 2),
        basix.ufl.element("DG", "triangle", 2, lagrange_variant=basix.LagrangeVariant.legendre),
        basix.ufl.element("Bubble", "triangle", 3),
    ],
)
def test_other_elements_are_basix(element):
    X = np.random.default_rng(5).random((50, 2)) * 0.5
    assert _verified(element, 1) is None
    assert np.array_equal(tabulate(element, 1, X), element.tabulate(1, X))

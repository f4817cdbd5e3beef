"""The driver's 1 kHz interpolation: the quintic meets both end states and reproduces a quintic."""

from __future__ import annotations

import numpy as np

from wosplan.drivers.libfranka.driver import _eval, quintic


def test_quintic_meets_both_end_states() -> None:
    rng = np.random.default_rng(3)
    p0, v0, a0, p1, v1, a1 = rng.normal(size=(6, 7))
    c = quintic(p0, v0, a0, p1, v1, a1, 0.013)
    for got, want in zip(_eval(c, 0.0), (p0, v0, a0), strict=True):
        np.testing.assert_allclose(got, want, atol=1e-12)
    for got, want in zip(_eval(c, 0.013), (p1, v1, a1), strict=True):
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


def test_samples_of_a_quintic_are_interpolated_exactly() -> None:
    # a planned min-jerk segment is a quintic: two 100 Hz samples of it give it back in between
    coef = np.array([0.3, -0.2, 1.5, -4.0, 6.0, -2.0])
    q = np.polynomial.Polynomial(coef)
    t0, t1 = 0.37, 0.38
    seg = quintic(
        *(np.array([f(t0)]) for f in (q, q.deriv(), q.deriv(2))),
        *(np.array([f(t1)]) for f in (q, q.deriv(), q.deriv(2))),
        t1 - t0,
    )
    for s in np.linspace(0.0, t1 - t0, 11):
        assert abs(_eval(seg, s)[0][0] - q(t0 + s)) < 1e-12

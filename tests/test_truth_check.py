"""The truth check itself: it must fail on what it is there to catch (an overfitted curve, biased
coefficients), with numbers worked out here."""
import numpy as np
import pytest

from pipeline import model, truth

R_CM = 2.5


def test_coefficients_chi2_closed_form():
    # one coefficient 3 sigma off, the other exact: chi2 = 9 on 2
    chi2, dof, p = truth.coefficient_chi2([0.2 + 3e-3, -6e-3], [0.2, -6e-3], np.diag([1e-6, 1e-8]))
    assert dof == 2 and chi2 == pytest.approx(9.0) and p == pytest.approx(np.exp(-4.5))
    # a higher degree than the truth's: the true coefficients padded with zeros
    chi2, dof, _ = truth.coefficient_chi2([0.2, -6e-3, 2e-4], [0.2, -6e-3], np.diag([1e-6, 1e-8, 1e-8]))
    assert dof == 3 and chi2 == pytest.approx(4.0)
    # a lower degree than the truth's: another polynomial, left to the curve check
    assert truth.coefficient_chi2([0.2], [0.2, -6e-3], np.diag([1e-6])) == (None, 0, None)


def test_an_overfitted_curve_is_not_forgiven_by_its_own_band():
    """A degree-7 fit 0.9 um off a degree-5 truth at the plate's edge, its own band there wide (0.35 um, so
    3 bands would pass it), the band of the true degree's fit 0.1 um: the check fails it."""
    A_true = [0.2, -6e-3]
    rho_hi = 4.2
    # the error: a degree-7 term scaled to 0.9 um at rho_hi
    shape = lambda r: model.radial_distortion_um(r, R_CM, [0.0, 0.0, 1.0])  # noqa: E731
    A_est = [0.2, -6e-3, 0.9 / abs(shape(rho_hi))]
    wide = np.diag([1e-5, 1e-7, (0.35 / abs(shape(rho_hi))) ** 2])
    err, z, ok = truth._curve_errors(0.2, rho_hi, R_CM, A_est, A_true, wide)
    assert err == pytest.approx(0.9, rel=1e-3) and ok     # what the old rule (the selected degree's band) said
    narrow = np.diag([(0.1 / abs(model.radial_distortion_um(rho_hi, R_CM, [1.0]))) ** 2, 1e-12])
    err, z, ok = truth._curve_errors(0.2, rho_hi, R_CM, A_est, A_true, narrow)
    assert not ok and z > 3

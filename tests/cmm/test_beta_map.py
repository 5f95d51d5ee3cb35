"""Component map-making with many mixing parameters, on noiseless data of one 150 GHz
focal plane: β_d per pixel of a low-resolution map (nside_beta 2) and the blind dust
column. Real kernels on the default OpenCL device (PoCL on CI), nside 16, 31 detectors,
200 samples, 4 sub-frequencies, float64 (the test case of tests/cmm_case.py).

The data are the per-sub-frequency FMM acquisition applied to the mixed sky, made by
the host mixing E of the true β_d map (PixelMixing), or with a dust column no MBB
describes (blind)."""
import cmm_case
import numpy as np
import pytest
from cmm_case import NSIDE, SIGMA, SUB, relative_residual

from qubic_cl.cmm import ComponentMapMaker, component_blocks, mixing_matrix
from qubic_cl.cmm.spatial import PixelMixing, beta_regions, check_nside_beta, mixing_regions

NSIDE_BETA = 2
NREG = 12 * NSIDE_BETA ** 2
#: the true β_d map: 1.54 ± 0.1, one value per region
BETA_MAP = 1.54 + 0.1 * np.random.default_rng(0).uniform(-1, 1, NREG)


@pytest.fixture(scope="module")
def geometry():
    c = cmm_case.case()
    return c.inst, c.acq, c.Hj, c.s_true, c.good


@pytest.fixture(scope="module")
def case(geometry):
    inst, acq, Hj, s_true, good = geometry
    E = PixelMixing(beta_regions(NSIDE, NSIDE_BETA), mixing_regions(SUB.nu, BETA_MAP))
    mm = ComponentMapMaker(acq, Hj(E(s_true)), np.full(inst.ndet, SIGMA))
    return mm, s_true, good


def test_regions_are_the_healpix_parents():
    import healpy as hp
    reg = beta_regions(NSIDE, NSIDE_BETA)
    th, ph = hp.pix2ang(NSIDE, np.arange(12 * NSIDE ** 2))
    assert np.array_equal(reg, hp.ang2pix(NSIDE_BETA, th, ph))
    assert np.array_equal(np.bincount(reg), np.full(NREG, (NSIDE // NSIDE_BETA) ** 2))
    for bad in (0, 3, 32, 2.0, True):
        with pytest.raises(ValueError, match="nside_beta"):
            check_nside_beta(bad, NSIDE)


def test_pixel_mixing_is_the_mixing_matrix_and_adjoint():
    """E of a uniform β_d map is W ⊗ 1 at every pixel; <E x, y> = <x, Eᵀ y>."""
    rng = np.random.default_rng(1)
    reg = beta_regions(NSIDE, NSIDE_BETA)
    x = rng.normal(size=(2, 3, reg.size))
    y = rng.normal(size=(SUB.nsub, 3, reg.size))
    E = PixelMixing(reg, mixing_regions(SUB.nu, np.full(NREG, 1.6)))
    np.testing.assert_allclose(E(x), np.einsum("jc,cip->jip", mixing_matrix(SUB.nu, 1.6), x),
                               rtol=1e-14)
    E.set_mixing(mixing_regions(SUB.nu, BETA_MAP))
    assert np.vdot(E(x), y) == pytest.approx(np.vdot(x, E.T(y)), rel=1e-13)


def test_per_pixel_blocks_are_each_pixels_blocks(case):
    """component_blocks with one W per pixel equals the constant-W blocks of each region's
    pixels."""
    mm = case[0]
    reg = beta_regions(NSIDE, NSIDE_BETA)[mm.pixels.pixels]
    Ws = mixing_regions(SUB.nu, BETA_MAP)
    C = mm.sub_blocks[0]
    got = component_blocks(C, Ws[reg])
    for r in np.unique(reg):
        np.testing.assert_allclose(got[reg == r], component_blocks(C[reg == r], Ws[r]),
                                   rtol=1e-13, atol=0)


def test_uniform_beta_map_system_is_the_constant_beta_system(case):
    """H_sub E at a uniform β_d map is the mixing acquisition at that β_d: the same A, b
    and χ² (float64 sums in another order: 1e-12); the two PCGs then take the same path
    up to the ill-conditioned directions (edge pixels' dust), so the solutions agree to
    the PCG tolerance on the well-covered pixels."""
    mm, _, good = case
    a = mm.solve(1.5)
    b = mm.solve_map(np.full(NREG, 1.5))
    problem = mm._map_system(NSIDE_BETA)[2]
    x = np.random.default_rng(2).normal(size=mm.problem.shape)
    np.testing.assert_allclose(problem.A(x), mm.problem.A(x), rtol=1e-12,
                               atol=1e-12 * np.abs(mm.problem.A(x)).max())
    np.testing.assert_allclose(problem.b(), mm.problem.b(), rtol=1e-12,
                               atol=1e-12 * np.abs(mm.problem.b()).max())
    assert mm.chi2(a.pcg.x, mm._map_system(NSIDE_BETA)[1]) == pytest.approx(a.chi2, rel=1e-10)
    assert a.pcg.converged and b.pcg.converged
    scale = np.abs(a.maps[..., good]).max()
    assert np.abs(a.maps - b.maps)[..., good].max() < 1e-6 * scale


def test_profile_gradient_is_the_derivative_of_the_profile(case):
    """dχ²/dβ_r of the fit (variable projection, mm.residual_maps) against the central
    difference of the profile χ² (each side re-solved), on the best-covered region, with
    the PCG converged to 1e-14 (the derivative is exact only at the minimum in s;
    measured agreement 1e-6)."""
    mm = case[0]
    tol, mm.tol = mm.tol, 1e-14
    try:
        reg = beta_regions(NSIDE, NSIDE_BETA)[mm.pixels.pixels]
        r = np.bincount(reg).argmax()
        beta = BETA_MAP.copy()
        beta[r] += 0.05
        sol = mm.solve_map(beta)
        y = mm.residual_maps(sol)[0]
        pix = mm.pixels.pixels
        q = np.einsum("ip,jip->jp", sol.maps[1][:, pix], y[:, :, pix])
        dW = np.log(SUB.nu / mm.nu0)[None, :] * sol.mixing[0][reg, :, 1]
        g = -2 * (dW * q.T).sum(1)[reg == r].sum()
        e, f = 1e-4, []
        for sign in (1, -1):
            b = beta.copy()
            b[r] += sign * e
            f.append(mm.solve_map(b, x0=sol.pcg.x).chi2)
        assert g == pytest.approx((f[0] - f[1]) / (2 * e), rel=1e-4)
    finally:
        mm.tol = tol


@pytest.mark.slow
def test_beta_map_fit_recovers_the_well_covered_regions(case):
    """From a uniform start at 1.54 (the truth is 1.54 ± 0.1 per region): measured β_d
    errors 1e-4, 5e-4 and 5e-4 in the three regions holding well-covered pixels, 11
    trials, 15 s. Regions at
    the patch edge (a few pixels, seen by few peaks) keep β_d near the start: the TOD
    hardly constrain them, and the χ² is flat there."""
    mm, s_true, good = case
    fit = mm.fit_beta_map(1.54, NSIDE_BETA, beta_tol=1e-3)
    assert fit.converged and 3 <= len(fit.history) <= 100
    assert fit.beta_d.shape == (NREG,)
    reg = beta_regions(NSIDE, NSIDE_BETA)
    seen = np.unique(reg[mm.pixels.pixels])
    assert np.all(np.isnan(np.delete(fit.beta_d, seen)))
    assert np.all(np.isfinite(fit.beta_d[seen]))
    for r in np.unique(reg[good]):
        assert abs(fit.beta_d[r] - BETA_MAP[r]) < 0.01, (r, fit.beta_d[r], BETA_MAP[r])
    assert np.all(relative_residual(fit.solution.maps, s_true, good)[0] < 0.01)
    assert fit.solution.chi2_per_sample == min(s.chi2_per_sample for s in fit.history)
    assert fit.history[0].chi2_per_sample > 100 * fit.solution.chi2_per_sample


@pytest.mark.slow
def test_blind_fit_recovers_a_dust_column_no_mbb_describes(geometry):
    """The true dust column is the MBB at 1.54 times 1 + (+4 %, −3 %) at the two inner
    sub-frequencies, and the MBB itself at the two anchors (the lowest and highest
    sub-frequency): the blind fit started from that MBB finds the inner elements (measured
    8e-8 relative, 7 trials, 13 s) and the CMB (measured ≤ 2.5e-6 of its RMS on the
    well-covered pixels); the constant-β fit on the same data goes to β_d = 2.41 and
    leaves 6 % (I), 71 % (Q) and 92 % (U) of the CMB RMS in its CMB map."""
    inst, acq, Hj, s_true, good = geometry
    W = mixing_matrix(SUB.nu, 1.54)
    W[1:3, 1] *= [1.04, 0.97]
    mm = ComponentMapMaker(acq, Hj(np.einsum("jc,csp->jsp", W, s_true)),
                           np.full(inst.ndet, SIGMA))
    fit = mm.fit_blind(1.54, tol=1e-6)
    assert fit.converged and fit.beta_d is None
    got = fit.solution.mixing[0]
    assert np.array_equal(got[[0, 3]], W[[0, 3]])                    # the anchors
    np.testing.assert_allclose(got[1:3, 1], W[1:3, 1], rtol=1e-5)
    assert np.all(got[:, 0] == 1)
    rel_blind = relative_residual(fit.solution.maps, s_true, good)[0]
    assert np.all(rel_blind < 1e-4), rel_blind
    const = mm.fit_beta(1.54, beta_tol=1e-3)
    assert relative_residual(const.solution.maps, s_true, good)[0].max() > 10 * rel_blind.max()


def test_bad_input_refused(case):
    mm = case[0]
    with pytest.raises(ValueError, match="beta_map"):
        mm.solve_map(np.full(NREG + 1, 1.5))
    with pytest.raises(ValueError, match="beta_map"):
        mm.solve_map(np.full(NREG, 4.0))
    with pytest.raises(ValueError, match="nside_beta"):
        mm.fit_beta_map(1.5, 3)
    with pytest.raises(ValueError, match="beta0"):
        mm.fit_beta_map(np.full(NREG - 1, 1.5), NSIDE_BETA)
    with pytest.raises(ValueError, match="beta0"):
        mm.fit_beta_map(0.2, NSIDE_BETA)
    for kw, name in ((dict(beta_tol=0.0), "beta_tol"), (dict(step=np.nan), "step"),
                     (dict(max_outer=1), "max_outer")):
        with pytest.raises(ValueError, match=name):
            mm.fit_beta_map(1.5, NSIDE_BETA, **kw)
    with pytest.raises(ValueError, match="anchors"):
        mm.fit_blind(1.5, anchors=[(0, 0), (0, 0)])
    with pytest.raises(ValueError, match="anchors"):
        mm.fit_blind(1.5, anchors=[(0, 0), (1, 2)])
    with pytest.raises(ValueError, match="beta0"):
        mm.fit_blind(5.0)

"""External (Planck-like) maps in component map-making: the external term against an
explicit construction, and its effect on noiseless data of the tests/cmm case (one
150 GHz focal plane of 31 detectors, 200 samples, 4 sub-frequencies, nside 16, float64):
the patch edges regularised, β_d still found, the gradients of the β_d-map and blind fits
exact with the external χ² in them. The external maps are the true components mixed at
143, 217 and 353 GHz, weighted by the Planck depths (``instrument.planck``) outside the
patch (coverage > 0.2 max) and zero inside, without noise; their σ are the Planck depths
× 100 (``LEVEL``), which keeps the external weights per pixel near this tiny QUBIC's
(~1e-4 µK⁻² per pixel: 6200 samples): at the Planck depths they would outweigh QUBIC by
1e5 and the PCG's relative residual ‖b − A x‖/‖b‖ would measure the edges only."""
import cmm_case
import numpy as np
import pytest
from cmm_case import BETA, NSIDE, SIGMA, SUB, relative_residual

from qubic_cl.cmm import ComponentMapMaker, mixing_matrix
from qubic_cl.cmm.external import ExternalChannel, ExternalTerm
from qubic_cl.cmm.spatial import beta_regions
from qubic_cl.instrument.planck import planck_sigma
from qubic_cl.mapmaking.blocks import coupled_to_full
from qubic_cl.mapmaking.problem import PixelSet

LEVEL = 100.0
CHANNELS = (143, 217, 353)


def channels(s_true, outside, beta=BETA):
    out = []
    for ch in CHANNELS:
        a = mixing_matrix([ch * 1e9], beta)[0]
        w = outside[None, :] / (LEVEL * planck_sigma(ch, NSIDE)[:, None]) ** 2
        out.append(ExternalChannel(ch * 1e9, np.einsum("c,csp->sp", a, s_true), w,
                                   f"Planck {ch}"))
    return out


@pytest.fixture(scope="module")
def case():
    c = cmm_case.case()
    return c.inst, c.acq, c.Hj, c.s_true, c.patch, c.good


def test_external_term_is_the_explicit_sum():
    """A_ext, b_ext, χ²_ext and the blocks against dense numpy of the module formulas,
    with per-pixel mixing rows; A_ext symmetric."""
    rng = np.random.default_rng(0)
    nside, ncomp = 4, 2
    px = PixelSet(nside, np.sort(rng.choice(192, 40, replace=False)))
    chans = [ExternalChannel(nu, rng.normal(size=(3, 192)),
                             rng.uniform(0, 2, (3, 192)) * (rng.random(192) > 0.3))
             for nu in (143e9, 353e9)]
    t = ExternalTerm(chans, px, ncomp)
    rows = [rng.normal(size=(px.n, ncomp)), rng.normal(size=ncomp)]
    t.set_mixing(rows)
    # dense: data index (f, i, p), unknown index (c, i, p)
    n = px.n
    M = np.zeros((2, 3, n, ncomp, 3, n))
    for f, a in enumerate(rows):
        a = np.broadcast_to(a, (n, ncomp))
        for i in range(3):
            M[f, i, np.arange(n), :, i, np.arange(n)] = a
    M = M.reshape(6 * n, 3 * ncomp * n)
    w = np.concatenate([px.pack(c.weight).ravel() for c in chans])
    m = np.concatenate([px.pack(c.maps).ravel() for c in chans])
    A = M.T @ (w[:, None] * M)
    x = rng.normal(size=(ncomp, 3, n))
    np.testing.assert_allclose(t.hthn_packed(x, px.pixels).ravel(), A @ x.ravel(), rtol=1e-12,
                               atol=1e-12)
    np.testing.assert_allclose(px.pack(t.rhs(ncomp)).ravel(), M.T @ (w * m), rtol=1e-12,
                               atol=1e-12)
    r = m - M @ x.ravel()
    assert t.chi2(x) == pytest.approx(r @ (w * r), rel=1e-12)
    blocks = coupled_to_full(t.blocks(), ncomp)               # (n, 3 ncomp, 3 ncomp)
    Ar = A.reshape(ncomp, 3, n, ncomp, 3, n)
    for p in range(n):
        np.testing.assert_allclose(blocks[p], Ar[:, :, p, :, :, p].reshape(6, 6), atol=1e-12)
    batch = t.hthn_packed_batch(np.stack([x, 2 * x]), px.pixels)
    np.testing.assert_allclose(batch[1], 2 * t.hthn_packed(x, px.pixels), rtol=1e-12)


def test_external_term_refuses_bad_input():
    px = PixelSet(4, np.arange(10))
    good = dict(nu=143e9, maps=np.zeros((3, 192)), weight=np.ones((3, 192)))
    for kw, match in ((dict(maps=np.zeros((3, 191))), "maps"),
                      (dict(weight=-np.ones((3, 192))), "weight"),
                      (dict(maps=np.full((3, 192), np.nan)), "maps"),
                      (dict(nu=143.0), "nu")):
        with pytest.raises(ValueError, match=match):
            ExternalTerm([ExternalChannel(**{**good, **kw})], px, 2)
    t = ExternalTerm([ExternalChannel(**good)], px, 2)
    with pytest.raises(ValueError, match="external mixing"):
        t.set_mixing([np.ones(3)])


def test_external_data_regularise_the_edges(case):
    """At the true β_d, QUBIC alone leaves the pixels outside the patch (reached by few
    peaks) unconstrained: measured CMB Q/U residual 43× and 155× their RMS there; with the
    Planck-like maps < 1e-7 of it (asserted < 1 %), inside the patch the CMB within 4e-5
    of its RMS, and the PCG takes 47 iterations instead of 287."""
    inst, acq, Hj, s_true, patch, good = case
    tod = Hj(np.einsum("jc,csp->jsp", mixing_matrix(SUB.nu, BETA), s_true))
    sig = np.full(inst.ndet, SIGMA)
    alone = ComponentMapMaker(acq, tod, sig)
    edge = alone.pixels.mask() & ~patch
    ext = ComponentMapMaker(acq, tod, sig, external=channels(s_true, ~patch))
    assert ext.nsamples == alone.nsamples + 3 * 3 * edge.sum()

    def rel(maps, sel):
        return relative_residual(maps, s_true, sel)

    a, b = alone.solve(BETA), ext.solve(BETA)
    assert b.pcg.converged and b.pcg.niter < a.pcg.niter / 3
    assert rel(a.maps, edge)[0, 1:].min() > 1.0            # unconstrained edges
    assert np.all(rel(b.maps, edge) < 0.01)
    assert np.all(rel(b.maps, good) < 1e-4)
    assert b.external_mixing.shape == (3, 2)


@pytest.mark.slow
def test_beta_fit_with_external_data(case):
    """From β_d − 0.2: measured |δβ| 1e-5 with beta_tol 1e-4, the χ² minimum now shaped
    by QUBIC and the external channels together."""
    inst, acq, Hj, s_true, patch, _ = case
    tod = Hj(np.einsum("jc,csp->jsp", mixing_matrix(SUB.nu, BETA), s_true))
    mm = ComponentMapMaker(acq, tod, np.full(inst.ndet, SIGMA), external=channels(s_true, ~patch))
    fit = mm.fit_beta(BETA - 0.2, beta_tol=1e-4)
    assert fit.converged and abs(fit.beta_d - BETA) < 1e-3


def test_beta_map_gradient_includes_the_external_term(case):
    """The β_d-map fit's gradient (QUBIC + external parts) against the central difference
    of the profile, PCG to 1e-14, on the region with most unknowns and on one holding
    external data only at its pixels outside the patch."""
    inst, acq, Hj, s_true, patch, _ = case
    tod = Hj(np.einsum("jc,csp->jsp", mixing_matrix(SUB.nu, BETA), s_true))
    mm = ComponentMapMaker(acq, tod, np.full(inst.ndet, SIGMA),
                           external=channels(s_true, ~patch), tol=1e-14)
    reg = beta_regions(NSIDE, 2)[mm.pixels.pixels]
    beta = np.full(48, BETA)
    regions = [np.bincount(reg).argmax(), reg[~patch[mm.pixels.pixels]][0]]
    beta[regions] += 0.03
    sol = mm.solve_map(beta)
    d, pix = 1, mm.pixels.pixels
    g = np.zeros(48)
    for W, y in zip(sol.mixing, mm.residual_maps(sol)):
        q = np.einsum("ip,jip->jp", sol.maps[d][:, pix], y[:, :, pix])
        g += np.bincount(reg, ((np.log(SUB.nu / mm.nu0)[None] * W[reg, :, d]) * q.T).sum(1),
                         minlength=48)
    for k, r in enumerate(mm.external.residuals(sol.pcg.x)):
        da = np.log(mm.external.nu[k] / mm.nu0) * sol.external_mixing[k][:, d]
        g += np.bincount(reg, da * (sol.pcg.x[d] * r).sum(0), minlength=48)
    g *= -2
    for r in regions:
        e, f = 1e-5, []
        for sign in (1, -1):
            b = beta.copy()
            b[r] += sign * e
            f.append(mm.solve_map(b, x0=sol.pcg.x).chi2)
        assert g[r] == pytest.approx((f[0] - f[1]) / (2 * e), rel=1e-4), r


@pytest.mark.slow
def test_blind_fit_with_a_353_anchor(case):
    """With external channels the blind fit frees their dust elements too; the default
    anchors are the lowest frequency (the lowest QUBIC sub-frequency) and the highest
    (353 GHz = ν₀, where the MBB is 1). The true column: the MBB at 1.54 times 1.04 and
    0.97 at the inner sub-frequencies; the fit recovers it and the 143 and 217 GHz
    elements (measured 2e-6 relative, 50 trials, with tol 1e-7; at tol 1e-5 an iteration
    of slow progress stops it at 8e-4 after 14 trials)."""
    inst, acq, Hj, s_true, patch, good = case
    W = mixing_matrix(SUB.nu, BETA)
    W[1:3, 1] *= [1.04, 0.97]
    mm = ComponentMapMaker(acq, Hj(np.einsum("jc,csp->jsp", W, s_true)),
                           np.full(inst.ndet, SIGMA), external=channels(s_true, ~patch))
    fit = mm.fit_blind(BETA, tol=1e-7, max_outer=200)
    assert fit.converged
    np.testing.assert_allclose(fit.solution.mixing[0][:, 1], W[:, 1], rtol=1e-4)
    ext = fit.solution.external_mixing
    np.testing.assert_allclose(ext[:, 1], mixing_matrix([c * 1e9 for c in CHANNELS], BETA)[:, 1],
                               rtol=1e-4)
    assert ext[2, 1] == 1.0                                   # 353 GHz: the anchor, ν₀

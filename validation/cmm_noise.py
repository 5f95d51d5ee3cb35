"""Component map-making with noise: the scatter of the fitted constant β_d over noise
realisations against its Fisher estimate.

The Fisher information of β_d with the component maps profiled out is the curvature of
the noiseless profile: χ²_prof(β_d* + δ) = δ² F on noiseless data (χ²_prof(β_d*) = 0),
so σ_F = δ / √χ²_prof(β_d* + δ) (the mean of ±δ, δ = 10⁻³). White noise of σ per sample
is then added (its level set so that σ_F = ``--sigma-beta``; σ_F ∝ σ) and β_d fitted on
each realisation from the truth (``fit_beta``, step σ_F, tolerance σ_F/100). Printed and
written (``--out``): σ_F, the mean and standard deviation of the fitted β_d, their ratio
with its 1σ sampling error 1/√(2(n − 1)), and seconds. The test case of tests/cmm: one
150 GHz focal plane of 31 detectors, 200 samples, 4 sub-frequencies, nside 16, float64.

    .venv/bin/python validation/cmm_noise.py --nreal 30 --out validation/results/cmm_noise.json
"""
import argparse
import json
import time

import numpy as np

from qubic_cl.cmm import ComponentMapMaker, mixing_matrix
from qubic_cl.instrument.bands import sub_bands
from qubic_cl.instrument.instrument import QubicInstrument
from qubic_cl.operators.acquisition import Acquisition, polychromatic_acquisition
from qubic_cl.pointing import Pointing
from qubic_cl.sky import cmb_map, dust_template

NSIDE, BETA = 16, 1.54


def case():
    """The noiseless TOD, its acquisition and detector count of the test case."""
    sb = sub_bands(150, 4)
    inst = QubicInstrument(150, detectors=slice(0, 992, 32))
    pointing = Pointing.random(200, seed=7)
    s_true = np.stack([cmb_map(NSIDE, seed=1), dust_template(NSIDE, seed=2)])
    Hj = polychromatic_acquisition(inst, pointing, NSIDE, sb, per_subfrequency_maps=True,
                                   dtype=np.float64)
    tod = Hj(np.einsum("jc,csp->jsp", mixing_matrix(sb.nu, BETA), s_true))
    acq = Acquisition(inst, pointing, NSIDE, sb.nu, sb.dnu, mixing=mixing_matrix(sb.nu, BETA),
                      dtype=np.float64)
    return acq, tod


def fisher_sigma(acq, tod, sigma, delta=1e-3) -> float:
    """σ_F of β_d for white noise σ [W] per sample, from the noiseless profile."""
    mm = ComponentMapMaker(acq, tod, np.full(acq.ndet, sigma), tol=1e-12)
    x0 = mm.solve(BETA).pcg.x
    chi2 = np.mean([mm.solve(BETA + s * delta, x0=x0).chi2 for s in (1, -1)])
    return delta / np.sqrt(chi2)


def scatter(acq, tod, sigma, sigma_f, nreal, seed=0, log=print) -> np.ndarray:
    """The fitted β_d of ``nreal`` noise realisations (white, σ per sample)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(nreal):
        d = tod + rng.normal(0, sigma, tod.shape)
        mm = ComponentMapMaker(acq, d, np.full(acq.ndet, sigma))
        fit = mm.fit_beta(BETA, beta_tol=sigma_f / 100, step=sigma_f)
        out.append(fit.beta_d)
        log(f"  realisation {k}: beta_d {fit.beta_d:.5f} ({len(fit.history)} steps, "
            f"{fit.seconds:.1f} s)")
    return np.array(out)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--nreal", type=int, default=30)
    p.add_argument("--sigma-beta", type=float, default=0.02, help="target Fisher σ of β_d")
    p.add_argument("--out", help="write the result (JSON) here")
    a = p.parse_args()
    t0 = time.perf_counter()
    acq, tod = case()
    ref = 1e-17
    sigma = ref * a.sigma_beta / fisher_sigma(acq, tod, ref)
    sigma_f = fisher_sigma(acq, tod, sigma)
    print(f"noise {sigma:.3e} W per sample: Fisher sigma(beta_d) = {sigma_f:.5f}")
    betas = scatter(acq, tod, sigma, sigma_f, a.nreal)
    n = betas.size
    res = {"beta_true": BETA, "nreal": n, "sigma_per_sample": sigma, "sigma_fisher": sigma_f,
           "beta_mean": float(betas.mean()), "beta_std": float(betas.std(ddof=1)),
           "ratio": float(betas.std(ddof=1) / sigma_f),
           "ratio_error": float(1 / np.sqrt(2 * (n - 1))),
           "bias_over_error": float((betas.mean() - BETA) / (sigma_f / np.sqrt(n))),
           "betas": betas.tolist(), "seconds": time.perf_counter() - t0}
    print(f"beta_d over {n} realisations: mean {res['beta_mean']:.5f} (bias "
          f"{res['bias_over_error']:+.2f} sigma_F/sqrt(n)), std {res['beta_std']:.5f} = "
          f"{res['ratio']:.3f} +- {res['ratio_error']:.3f} sigma_F; {res['seconds']:.0f} s")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()

"""Component map-making on the skies of the dust-complexity scan: how far a β_d map and
the blind dust column remove what a constant β_d leaves in the CMB map.

For each sky (``sky.dust_model``, default ``decorrelated``) of the depth-matched small
configuration (the scan's per-sky configuration at nrec 1), the noiseless TOD of both
bands (float64) are fitted by component map-making, QUBIC alone, in three modes: one β_d
over the patch (``fit_beta``), a β_d map at ``--nside-beta`` (``fit_beta_map``) and the
blind dust column (``fit_blind``, anchored at the lowest and highest sub-frequencies on
the starting MBB), each started from the sky's β_d + 0.1 with every PCG to ``--fit-tol``
(1e-8: at 1e-6 the χ² floor hides the profile's minimum, validation/fmm_vs_cmm.py).
Printed and written (``--out``/<sky>/modes.json, then ``--json``): per mode the CMB
map's Q/U residual RMS on the patch [µK_CMB] against the CMB's, and the best-fit r of its
noiseless BB spectrum (the likelihood, mask and binning of validation/fmm_vs_cmm.py, whose
spectra stage of the same sky must be in ``--fmm-vs-cmm``), beside that of the input CMB:
their difference is the shift of r the dust leaves, with no Monte-Carlo error. Each mode is
a file, skipped when there (resumable), with its seconds.

    .venv/bin/python validation/cmm_dust_models.py --fmm-vs-cmm OUT --out OUT2 \
        --json validation/results/cmm_dust_models_small.json
"""
import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import fmm_vs_cmm as fc  # noqa: E402  (the comparison's set-up, reused)

from qubic_cl.io import load_npz, save_npz  # noqa: E402
from qubic_cl.sky.model import cmb_from_config  # noqa: E402
from qubic_cl.workflows.cases import small_config  # noqa: E402
from qubic_cl.workflows.scan import SKIES, scan_config  # noqa: E402

MODES = ("constant", "beta-map", "blind")


def fit_mode(c, sim, mode, nside_beta, fit_tol):
    beta0 = c.sky.beta_d + 0.1
    mm = fc.cmm(c, sim, beta0, np.float64, tol=fit_tol)
    if mode == "constant":
        fit = mm.fit_beta(beta0, beta_tol=1e-3)
    elif mode == "beta-map":
        fit = mm.fit_beta_map(beta0, nside_beta, beta_tol=1e-3, max_outer=60)
    else:
        fit = mm.fit_blind(beta0, tol=1e-4, max_outer=60)
    return fit


def _qu_rms(seen):
    """RMS of the Q and U of a (3, npix) map on the pixels ``seen``."""
    return lambda m: np.sqrt(np.mean(m[1:, seen] ** 2, axis=-1))


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--fmm-vs-cmm", type=Path, required=True,
                   help="the --out folder of validation/fmm_vs_cmm.py (its spectra stage)")
    p.add_argument("--out", type=Path, default=Path("cmm_dust_models"))
    p.add_argument("--skies", nargs="+", default=["decorrelated"], choices=SKIES)
    p.add_argument("--spectra-sky", choices=fc.SKIES,
                   help="the sky whose spectra stage gives the mask, binning and noise "
                        "covariance of the noiseless r (default: each sky's own); the "
                        "same patch and noise, the covariance of a slightly other β_d")
    p.add_argument("--modes", nargs="+", default=list(MODES), choices=MODES)
    p.add_argument("--nside-beta", type=int, default=2)
    p.add_argument("--fit-tol", type=float, default=fc.FIT_TOL)
    p.add_argument("--json", type=Path, help="write all the rows here")
    a = p.parse_args()
    cfg = small_config()
    rows = []
    for sky in a.skies:
        c = scan_config(cfg, sky, 1)
        spath = a.fmm_vs_cmm / (a.spectra_sky or sky) / "spectra.npz"
        if not spath.is_file():
            raise SystemExit(f"{spath}: run validation/fmm_vs_cmm.py --skies {sky} first")
        sp = load_npz(spath)
        (a.out / sky).mkdir(parents=True, exist_ok=True)
        sim = None
        cmb_true = cmb_from_config(c)
        r_input = fc.noiseless_r(c, a.out / sky, sp, [cmb_true])[0]
        for mode in a.modes:
            path = a.out / sky / f"{mode}.npz"
            if not path.is_file():
                t0 = time.perf_counter()
                sim = fc.simulate(c) if sim is None else sim
                fit = fit_mode(c, sim, mode, a.nside_beta, a.fit_tol)
                seen = fc.patch(c, sim)
                beta = np.nan if fit.beta_d is None else fit.beta_d
                save_npz(path, cmb=fit.solution.maps[0], seenpix=seen, beta_d=beta,
                         converged=fit.converged, trials=len(fit.history),
                         pcg=sum(s.niter for s in fit.history),
                         seconds=time.perf_counter() - t0,
                         dust_column=np.concatenate([W[:, 1] for W in fit.solution.mixing])
                         if mode != "beta-map" else np.zeros(0))
            f = load_npz(path)
            seen = np.asarray(f["seenpix"], bool)
            res = np.asarray(f["cmb"]) - cmb_true
            rms = _qu_rms(seen)
            r = fc.noiseless_r(c, a.out / sky, sp, [np.asarray(f["cmb"])])[0]
            beta = np.asarray(f["beta_d"], float)
            row = dict(sky=sky, mode=mode, spectra_sky=a.spectra_sky or sky,
                       r_noiseless=r, r_input_cmb=r_input,
                       r_shift=r - r_input,
                       cmb_residual_rms_qu=rms(res).tolist(), cmb_rms_qu=rms(cmb_true).tolist(),
                       beta_d=None if beta.ndim == 0 and np.isnan(beta) else
                       (float(beta) if beta.ndim == 0 else
                        [None if np.isnan(b) else float(b) for b in beta]),
                       converged=bool(f["converged"]), trials=int(f["trials"]),
                       pcg_iterations=int(f["pcg"]), seconds=float(f["seconds"]),
                       dust_column=np.asarray(f["dust_column"]).tolist())
            rows.append(row)
            fc.log(f"{sky} {mode}: r shift {row['r_shift']:+.5f} (r {r:+.5f}, input CMB "
                   f"{r_input:+.5f}); CMB Q/U residual {rms(res)} of RMS {rms(cmb_true)} µK; "
                   f"{row['trials']} trials, {row['pcg_iterations']} PCG, "
                   f"{row['seconds']:.0f} s")
    if a.json:
        a.json.write_text(json.dumps({"rows": rows, "nside_beta": a.nside_beta,
                                      "fit_tol": a.fit_tol}, indent=1))


if __name__ == "__main__":
    main()

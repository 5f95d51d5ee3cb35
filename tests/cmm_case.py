"""The noiseless test case the component map-making tests share: one 150 GHz focal plane
of 31 detectors, 200 random pointings, 4 sub-frequencies, nside 16, float64, the CMB and
dust template of fixed seeds. Built once per test process (real kernels on the default
OpenCL device)."""
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from qubic_cl.cmm import mixing_matrix
from qubic_cl.instrument.bands import sub_bands
from qubic_cl.instrument.instrument import QubicInstrument
from qubic_cl.operators.acquisition import Acquisition, polychromatic_acquisition
from qubic_cl.pointing import Pointing
from qubic_cl.sky import cmb_map, dust_template

NSIDE, BETA = 16, 1.54
SUB = sub_bands(150, 4)
#: white noise per sample [W] of the noiseless solves (N⁻¹ = 1/σ²)
SIGMA = 1e-17


@dataclass(frozen=True)
class Case:
    """inst, pointing; s_true (2, 3, npix) CMB and dust at ν₀ [µK_CMB]; Hj the FMM
    acquisition with a map per sub-frequency (makes the data); acq the mixing acquisition
    the solvers use (its W is set by each solve); good (coverage > 0.5 max), patch
    (> 0.2 max) (npix,) bool."""

    inst: object
    pointing: object
    s_true: np.ndarray
    Hj: object
    acq: object
    good: np.ndarray
    patch: np.ndarray

    def tod(self, W):
        """Noiseless TOD of the sub-frequency skies Σ_c W[j, c] s_c (W (nsub, 2), or a
        (2, 3, npix) → (nsub, 3, npix) operator)."""
        sky = W(self.s_true) if callable(W) else np.einsum("jc,csp->jsp", W, self.s_true)
        return self.Hj(sky)


@lru_cache(maxsize=1)
def case() -> Case:
    inst = QubicInstrument(150, detectors=slice(0, 992, 32))            # 31 detectors
    pointing = Pointing.random(200, seed=7)
    s_true = np.stack([cmb_map(NSIDE, seed=1), dust_template(NSIDE, seed=2)])
    Hj = polychromatic_acquisition(inst, pointing, NSIDE, SUB, per_subfrequency_maps=True,
                                   dtype=np.float64)
    acq = Acquisition(inst, pointing, NSIDE, SUB.nu, SUB.dnu, mixing=mixing_matrix(SUB.nu, 2.0),
                      dtype=np.float64)
    cov = acq.coverage()
    return Case(inst, pointing, s_true, Hj, acq, cov > 0.5 * cov.max(), cov > 0.2 * cov.max())


def relative_residual(maps, s_true, sel):
    """(ncomp, 3) RMS of maps − truth over the truth's RMS, on the pixels ``sel``."""
    res = (maps - s_true)[..., sel]
    return np.sqrt((res ** 2).mean(-1) / (s_true[..., sel] ** 2).mean(-1))

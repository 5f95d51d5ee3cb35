"""The BB cross-spectrum sky model of the likelihood (spec 8.3, paper Eq. MCT).

For maps i ≤ j at frequencies ν_i, ν_j (spectra in row-major upper-triangle order,
(0,0), (0,1), …, (0,n−1), (1,1), …), in D_ℓ = ℓ(ℓ+1)C_ℓ/2π [µK_CMB²]::

    D_ℓ^{ij} = r D_ℓ^{tensor, r=1} + A_lens D_ℓ^{lensing}
             + A_d f_d(ν_i) f_d(ν_j) Δ_d^{q_d(ν_i, ν_j)} (ℓ/ℓ_p)^{α_d}
             + A_s f_s(ν_i) f_s(ν_j) Δ_s^{q_s(ν_i, ν_j)} (ℓ/ℓ_p)^{α_s}
             + ε √(|A_d||A_s|) [f_d(ν_i) f_s(ν_j) + f_s(ν_i) f_d(ν_j)] (ℓ/ℓ_p)^{(α_d+α_s)/2}

with ℓ_p = 80, f_d the modified black body (T_d = 20 K, ν₀ = 353 GHz, in its correct
form (e^{hν₀/kT} − 1)/(e^{hν/kT} − 1) (ν/ν₀)^{1+β}: the paper prints the exponential ratio
inverted) and f_s the synchrotron power law (ν₀ = 23 GHz), both in K_CMB and equal to 1
at ν₀, so A_d, A_s are the D_ℓ amplitudes [µK²] at ν₀ and ℓ = 80.

Decorrelation (our choice; the reference's current model has none, the code of the paper
fixes Δ_d = 1): the BICEP/Keck form q(ν_i, ν_j) = [ln(ν_i/ν_j) / ln(ν_a/ν_b)]², i.e. Δ is
the correlation coefficient between the pivot frequencies (ν_a, ν_b) = (217, 353) GHz for dust and
(23, 33) GHz for synchrotron, ℓ-independent. Auto-spectra are unaffected; Δ = 1 means no
decorrelation (the cross-spectrum is then √(auto_i auto_j)). The dust–synchrotron term is
not decorrelated.

CMB templates: ``qubic_cl.sky.cmb_spectra()`` BB C_ℓ (camb, Planck 2018 parameters)
indexed by the true ℓ, C^BB = A_lens · lensed_BB + r · tensor_BB.
``template_grid='reference'`` reproduces the reference's abscissae
``np.linspace(1, 4001, 4000)`` for the first 4000 entries (an off-by-≈1 shift in ℓ) for
comparisons.

Binning: either the bin effective ℓ (default; every term evaluated at ℓ_eff, the
reference's choice: C interpolated linearly at ℓ_eff, then D = ℓ_eff(ℓ_eff+1)C/2π), or
bandpower window functions ``windows`` (nbins, lmax+1) acting on the theory C_ℓ at
integer ℓ = 0..lmax, as NaMaster's ``NmtWorkspace.get_bandpower_windows()[3, :, 3, :]``
(BB→BB) whose bandpowers already are D_ℓ for an ``is_Dell`` binning; ``tophat_windows``
builds the unit-coupling equivalent of ``NmtBin`` linear bins.
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ..sky.cmb import cmb_spectra
from ..sky.seds import BETA_D, BETA_S, NU0_DUST, NU0_SYNC, T_D, dust_sed, sync_sed
from .spectra import spectrum_pairs

__all__ = ["PARAM_NAMES", "PARAM_DEFAULTS", "ELL_PIVOT", "SkyModel", "tophat_windows",
           "reference_ell_eff"]

#: Order of the full parameter vector taken by :class:`SkyModel`.
PARAM_NAMES = ("r", "A_lens", "A_d", "alpha_d", "beta_d", "Delta_d",
               "A_s", "alpha_s", "beta_s", "Delta_s", "eps")

#: Values of the parameters a caller does not give (no foregrounds, lensing on).
#: α_d = −0.42 (Planck 2018 XI, D_ℓ), α_s = −0.6 (BICEP/Keck), β_d, β_s of the sky module.
PARAM_DEFAULTS = {"r": 0.0, "A_lens": 1.0, "A_d": 0.0, "alpha_d": -0.42, "beta_d": BETA_D,
                  "Delta_d": 1.0, "A_s": 0.0, "alpha_s": -0.6, "beta_s": BETA_S,
                  "Delta_s": 1.0, "eps": 0.0}

ELL_PIVOT = 80.0
_IDX = {name: k for k, name in enumerate(PARAM_NAMES)}


def reference_ell_eff(lmin: int = 2, lmax: int = 512, delta_ell: int = 30,
                      ell_min_kept: float = 40.0) -> np.ndarray:
    """Bin ℓ_eff of the reference's ``NmtBin.from_lmax_linear(lmax, Δℓ)`` with ℓ_eff ≥ 40
    kept (spec 8.1): 46.5 + 30k, k = 0..15 for the defaults."""
    lo = np.arange(lmin, lmax - delta_ell + 1, delta_ell)
    ell_eff = lo + (delta_ell - 1) / 2.0
    return ell_eff[ell_eff >= ell_min_kept]


def tophat_windows(ell_edges, lmax: int | None = None, is_Dell: bool = True) -> np.ndarray:
    """(nbins, lmax+1) windows of linear bins [edges[b], edges[b+1]) with uniform weights
    acting on C_ℓ: bandpower b = mean over the bin of ℓ(ℓ+1)C_ℓ/2π (``is_Dell``) or of C_ℓ.
    This is NaMaster's binning with a unit mode-coupling matrix (full sky)."""
    edges = np.asarray(ell_edges, int)
    if edges.ndim != 1 or len(edges) < 2 or np.any(np.diff(edges) <= 0) or edges[0] < 0:
        raise ValueError("ell_edges: need ≥ 2 strictly increasing non-negative integers")
    lmax = edges[-1] - 1 if lmax is None else int(lmax)
    if lmax < edges[-1] - 1:
        raise ValueError(f"lmax = {lmax} below the last bin's upper ℓ {edges[-1] - 1}")
    ell = np.arange(lmax + 1)
    w = np.zeros((len(edges) - 1, lmax + 1))
    for b, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        w[b, lo:hi] = 1.0 / (hi - lo)
    if is_Dell:
        w *= ell * (ell + 1) / (2 * np.pi)
    return w


class SkyModel:
    """BB cross-spectra model of maps at frequencies ``nus`` (spec 8.3; see the module doc).

    Parameters
    ----------
    nus : (nmaps,) map frequencies [Hz] (QUBIC ν_rec of spec 4.3 or the Appendix-B
        effective frequencies; Planck maps at their nominal ν).
    ell_eff : (nbins,) bin effective ℓ; used unless ``windows`` is given.
    windows : (nbins, lmax+1) bandpower windows acting on C_ℓ (module doc), optional.
    T_d, nu0_d, nu0_s : dust temperature [K] and SED reference frequencies [Hz].
    decorr_pivots_d, decorr_pivots_s : (ν_a, ν_b) [Hz] at which Δ_d, Δ_s are defined.
    template_grid : 'true' (default: C_ℓ indexed by the true ℓ) or 'reference' (the
        reference's abscissae linspace(1, 4001, 4000), off by ≈ 1 in ℓ).
    ell_pivot : ℓ of the foreground amplitudes (80).

    Calling the model: ``model(params)`` with params (nparams,) or (nwalk, nparams) in
    :data:`PARAM_NAMES` order, or a mapping name → value (scalars or (nwalk,) arrays;
    missing names take :data:`PARAM_DEFAULTS`). Returns (nspec, nbins) or
    (nwalk, nspec, nbins) D_ℓ [µK²].
    """

    def __init__(self, nus, ell_eff=None, *, windows=None, T_d: float = T_D,
                 nu0_d: float = NU0_DUST, nu0_s: float = NU0_SYNC,
                 decorr_pivots_d=(217e9, 353e9), decorr_pivots_s=(23e9, 33e9),
                 template_grid: str = "true", ell_pivot: float = ELL_PIVOT):
        self.nus = np.atleast_1d(np.asarray(nus, float))
        if self.nus.ndim != 1 or np.any(self.nus <= 0) or not np.all(np.isfinite(self.nus)):
            raise ValueError("nus: need a 1-d array of positive frequencies [Hz]")
        if np.any(self.nus < 1e6):
            raise ValueError(f"nus: frequencies are in Hz (got {self.nus}); e.g. 150e9")
        if template_grid not in ("true", "reference"):
            raise ValueError(f"template_grid: 'true' or 'reference' (got {template_grid!r})")
        self.nmaps = len(self.nus)
        self.pairs = spectrum_pairs(self.nmaps)
        self.nspec = len(self.pairs)
        self._i = np.array([p[0] for p in self.pairs])
        self._j = np.array([p[1] for p in self.pairs])
        self.T_d, self.nu0_d, self.nu0_s = float(T_d), float(nu0_d), float(nu0_s)
        self.template_grid = template_grid
        self.ell_pivot = float(ell_pivot)

        if windows is not None:
            w = np.asarray(windows, float)
            if w.ndim != 2:
                raise ValueError(f"windows: need (nbins, lmax+1) (got shape {w.shape})")
            used = np.flatnonzero(np.any(w != 0, axis=0))
            if used.size == 0:
                raise ValueError("windows: all zero")
            if used[0] == 0:
                raise ValueError("windows: weight at ℓ = 0 (no BB power there); zero it")
            lmax_tab = cmb_spectra().lmax
            if used[-1] > lmax_tab:
                raise ValueError(f"windows extend to ℓ = {used[-1]} > template lmax {lmax_tab}")
            self.windows = w
            self._ell = used.astype(float)          # integer ℓ where some window is non-zero
            self._w = w[:, used]                    # (nbins, nℓ) acting on C_ℓ
            self._cl_factor = 2 * np.pi / (self._ell * (self._ell + 1))   # D_ℓ → C_ℓ
            # D_ℓ-weighted mean ℓ of each window (bandpower = Σ_ℓ W C_ℓ = Σ_ℓ W c_ℓ D_ℓ)
            wd = self._w * self._cl_factor
            self.ell_eff = (wd @ self._ell / wd.sum(axis=1) if ell_eff is None
                            else np.asarray(ell_eff, float))
            self.nbins = w.shape[0]
        else:
            if ell_eff is None:
                raise ValueError("give ell_eff (nbins,) or windows (nbins, lmax+1)")
            self.windows = None
            self.ell_eff = np.atleast_1d(np.asarray(ell_eff, float))
            if self.ell_eff.ndim != 1 or np.any(self.ell_eff <= 0):
                raise ValueError("ell_eff: need a 1-d array of positive ℓ")
            self._ell = self.ell_eff
            self.nbins = len(self.ell_eff)

        # CMB BB templates binned once: D_b for r = 1 tensor and for A_lens = 1 lensing.
        self.D_tensor = self._bin_D(self._cl_template(cmb_spectra().tensor_r1[2]))
        self.D_lensing = self._bin_D(self._cl_template(cmb_spectra().lensed_scalar[2]))
        self._log_ell = np.log(self._ell / self.ell_pivot)

        def q(pivots):
            a, b = (float(p) for p in pivots)
            return (np.log(self.nus[self._i] / self.nus[self._j]) / np.log(a / b)) ** 2
        self._q_d, self._q_s = q(decorr_pivots_d), q(decorr_pivots_s)

    @property
    def nparams(self) -> int:
        return len(PARAM_NAMES)

    @property
    def size(self) -> int:
        """Length of the flattened (spectrum-major, then ℓ) data vector."""
        return self.nspec * self.nbins

    # --- templates ----------------------------------------------------------------------
    def _cl_template(self, cl_table):
        """C_ℓ of a template at the model's ℓ (ℓ_eff or the windows' integer ℓ)."""
        if self.template_grid == "true":
            return np.interp(self._ell, np.arange(len(cl_table)), cl_table)
        n = len(cl_table) - 1                                   # 4000
        return np.interp(self._ell, np.linspace(1, n + 1, n), cl_table[:n])

    def _bin_D(self, cl):
        """Bandpowers (nbins,) (or (..., nbins)) of C_ℓ given at the model's ℓ."""
        if self.windows is None:
            return cl * self._ell * (self._ell + 1) / (2 * np.pi)
        return cl @ self._w.T

    def _power_law(self, alpha):
        """Binned (ℓ/ℓ_p)^α D_ℓ shape, (nwalk,) α → (nwalk, nbins)."""
        d = np.exp(alpha[:, None] * self._log_ell[None, :])
        if self.windows is None:
            return d
        return (d * self._cl_factor) @ self._w.T

    # --- evaluation ---------------------------------------------------------------------
    def as_array(self, params) -> np.ndarray:
        """Full parameter array (nwalk, nparams) from an array or a name → value mapping."""
        if isinstance(params, Mapping):
            unknown = set(params) - set(PARAM_NAMES)
            if unknown:
                raise ValueError(f"unknown parameter(s) {sorted(unknown)}; "
                                 f"known: {PARAM_NAMES}")
            cols = [np.atleast_1d(np.asarray(params.get(n, PARAM_DEFAULTS[n]), float))
                    for n in PARAM_NAMES]
            return np.stack(np.broadcast_arrays(*cols), axis=-1)
        p = np.asarray(params, float)
        if p.shape[-1:] != (self.nparams,) or p.ndim > 2:
            raise ValueError(f"params: need (nparams,) or (nwalk, nparams) with nparams = "
                             f"{self.nparams} in the order {PARAM_NAMES} (got {p.shape})")
        return np.atleast_2d(p)

    def __call__(self, params) -> np.ndarray:
        if isinstance(params, Mapping):
            single = all(np.ndim(v) == 0 for v in params.values())
        else:
            single = np.ndim(params) == 1
        p = self.as_array(params)
        c = {n: p[:, k] for n, k in _IDX.items()}
        out = (c["r"][:, None] * self.D_tensor + c["A_lens"][:, None] * self.D_lensing)
        out = np.broadcast_to(out[:, None, :], (len(p), self.nspec, self.nbins)).copy()

        i, j = self._i, self._j
        need_d = np.any(c["A_d"] != 0) or np.any(c["eps"] != 0)
        need_s = np.any(c["A_s"] != 0) or np.any(c["eps"] != 0)
        if need_d:
            fd = dust_sed(self.nus, c["beta_d"], self.T_d, self.nu0_d).T       # (nwalk, nmaps)
            sed_dd = fd[:, i] * fd[:, j] * c["Delta_d"][:, None] ** self._q_d
            out += (c["A_d"][:, None, None] * sed_dd[:, :, None]
                    * self._power_law(c["alpha_d"])[:, None, :])
        if need_s:
            fs = sync_sed(self.nus, c["beta_s"], self.nu0_s).T
            sed_ss = fs[:, i] * fs[:, j] * c["Delta_s"][:, None] ** self._q_s
            out += (c["A_s"][:, None, None] * sed_ss[:, :, None]
                    * self._power_law(c["alpha_s"])[:, None, :])
        if np.any(c["eps"] != 0):
            sed_ds = fd[:, i] * fs[:, j] + fs[:, i] * fd[:, j]
            amp = c["eps"] * np.sqrt(np.abs(c["A_d"] * c["A_s"]))
            out += (amp[:, None, None] * sed_ds[:, :, None]
                    * self._power_law(0.5 * (c["alpha_d"] + c["alpha_s"]))[:, None, :])
        return out[0] if single else out

    def flat(self, params) -> np.ndarray:
        """``model(params)`` flattened to (size,) or (nwalk, size), spectrum-major."""
        m = self(params)
        return m.reshape(m.shape[:-2] + (self.size,))

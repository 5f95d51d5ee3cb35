"""The files of a component map-making folder: what :func:`write_cmm` writes and
:func:`load_cmm` reads back, and the outer steps an interrupted fit resumes from
(:class:`OuterSteps`).

Files in the folder (``<output>/cmm`` by default; all written atomically):

* ``components.fits``: ncomp × (I, Q, U) columns ``I_CMB``, …, ``I_DUST``, … [µK_CMB],
  the CMB first, the dust at ν₀ (header ``NU0DUST`` [GHz]); 0 outside the unknown pixels;
* ``beta.fits``: the dust spectral index β_d fitted. One β_d over the patch: a binary
  table of one row (column ``BETA_D``); a map: a HEALPix map at ``nside_beta``, UNSEEN
  where the data do not constrain it. Its header card ``BETANSID`` is the nside of the β_d
  map (0: one value);
* ``cmm.json``: β_d, convergence, the outer steps (β_d, χ² per sample, PCG iterations,
  seconds), the mixing matrix of each band, the true β_d and the residual RMS on the patch
  when the sky is known, the configuration, the product record and the versions;
* the figures ``components.png`` (true / fitted / residual components, when the sky is
  known) and ``beta_history.png`` (β_d and χ² of the outer steps);
* ``outer_steps/``, while the fit runs: one npz archive per outer step done (its mixing,
  solution, χ², PCG iterations, seconds), removed once the files are written.
"""
from __future__ import annotations

import hashlib
import json
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import io, provenance
from ..io import InputFileError
from ..mapmaking.files import versions
from ..sky.seds import NU0_DUST

__all__ = ["CHECKPOINT", "PRODUCT_FILES", "CMMData", "OuterSteps", "component_columns",
           "load_cmm", "read_beta", "write_beta", "write_cmm"]

#: the files of a CMM product, and the folder of the outer steps kept until it is written
PRODUCT_FILES = ("components.fits", "beta.fits", "cmm.json", "components.png",
                 "beta_history.png")
CHECKPOINT = "outer_steps"
#: the FITS card of ``beta.fits`` holding the nside of the β_d map (0: one β_d)
BETA_CARD = "BETANSID"


def component_columns(components) -> list:
    """FITS column names ``I_CMB``, ``Q_CMB``, ``U_CMB``, ``I_DUST``, … of the components."""
    return [f"{s}_{c.upper()}" for c in components for s in "IQU"]


def _jsonable(v):
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple, np.ndarray)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not np.isfinite(v):
        return None                          # JSON has no NaN: unconstrained
    return v


def write_cmm(result, cfg, out, product: dict) -> list:
    """Write the maps, β_d and record of a component map-making ``result`` (a
    ``workflows.cmm.CMMResult``) of ``cfg`` into ``out``; returns the paths written (the
    figures: ``workflows.cmm``)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    ncomp = len(result.components)
    written = [io.save_map(out / "components.fits", result.maps.reshape(3 * ncomp, -1),
                           product=product, column_names=component_columns(result.components),
                           column_units="uK_CMB",
                           extra_header=[("COMPS", ",".join(result.components),
                                          "components, in the order of the columns"),
                                         ("NU0DUST", NU0_DUST / 1e9,
                                          "[GHz] reference frequency of the dust map"),
                                         ("TUNITS", "uK_CMB", "units of every column")])]
    written.append(write_beta(out / "beta.fits", result.beta_d, product))
    meta = dict(product=product, **result.record(), configuration=cfg.to_dict(),
                versions=versions())
    written.append(io.save_text(out / "cmm.json", json.dumps(_jsonable(meta), indent=2)))
    return written


def write_beta(path: Path, beta_d, product: dict) -> Path:
    """``beta.fits`` (module docstring) of ``beta_d`` (a number, an (12 nside²,) map with
    NaN where unconstrained, or None: NaN) carrying the record ``product``."""
    from astropy.io import fits
    card = json.dumps(product)
    if beta_d is None:                       # blind mixing: no β_d
        beta_d = np.nan
    if np.ndim(beta_d) == 0:
        hdu = fits.BinTableHDU.from_columns(
            [fits.Column(name="BETA_D", format="D", array=np.array([float(beta_d)]))],
            name="BETA_D")
        hdu.header[BETA_CARD] = (0, "nside of the beta_d map (0: one value)")
        hdu.header[provenance.FITS_CARD] = card

        def write(tmp):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")          # the long record card
                fits.HDUList([fits.PrimaryHDU(), hdu]).writeto(tmp, output_verify="silentfix")
        return io.atomic_write(path, write)
    import healpy as hp
    beta = np.asarray(beta_d, np.float64)
    nside = hp.npix2nside(beta.size)
    return io.save_map(path, np.where(np.isfinite(beta), beta, hp.UNSEEN), dtype=np.float64,
                       product=product,
                       extra_header=[(BETA_CARD, nside, "nside of the beta_d map")])


@dataclass
class CMMData:
    """A CMM folder read back: ``components`` (ncomp, 3, npix) [µK_CMB] with their
    ``names`` (CMB first); ``beta_d`` a float (one over the patch), an (12 nside_beta²,)
    map (NaN where unconstrained) or None (blind mixing); ``metadata`` the ``cmm.json``
    dictionary; ``product`` the record of the files (None for files that carry none)."""

    components: np.ndarray
    names: tuple
    beta_d: float | np.ndarray | None
    metadata: dict
    product: dict | None = None


def load_cmm(folder) -> CMMData:
    """Read a folder written by :func:`write_cmm`. FileNotFoundError when a file is
    missing; InputFileError naming two files and the keys that differ when they belong
    to different CMM products."""
    folder = Path(folder)
    names = ("components.fits", "beta.fits", "cmm.json")
    for n in names:
        if not (folder / n).is_file():
            raise FileNotFoundError(f"{folder / n} not found (run qubic-cl cmm first)")
    product = provenance.check_same_product([folder / n for n in names], "cmm")
    meta = io.read_json(folder / "cmm.json")
    maps = io.read_iqu_maps(folder / "components.fits")
    comps = tuple(meta.get("components", ()))
    if len(comps) != maps.shape[0]:
        raise InputFileError(f"{folder / 'cmm.json'} lists the components {list(comps)}, "
                             f"{folder / 'components.fits'} holds {maps.shape[0]}")
    return CMMData(maps, comps, read_beta(folder / "beta.fits"), meta, product)


def read_beta(path: Path):
    """β_d of a file of :func:`write_beta`: a float (None for NaN) or a map, NaN where
    unconstrained."""
    from astropy.io import fits
    try:
        with fits.open(path) as hdus:
            nside = int(hdus[1].header[BETA_CARD])
            if nside == 0:
                b = float(hdus[1].data["BETA_D"][0])
                return None if np.isnan(b) else b
    except (OSError, KeyError, IndexError, ValueError, TypeError) as exc:
        raise InputFileError(f"{path}: not a β_d file of qubic_cl ({exc})") from None
    import healpy as hp
    m = np.array(hp.read_map(path, dtype=np.float64))
    return np.where(m == hp.UNSEEN, np.nan, m)


class OuterSteps:
    """The outer steps of a fit already done, in the folder ``folder`` (one npz archive
    per step: ``key`` (what was solved: β_d or the mixing matrices, :meth:`key`), ``x`` the
    packed solution (ncomp, 3, n) float64, ``chi2``, ``niter``, ``converged``,
    ``seconds``, ``W<k>`` the mixing matrix of focal plane k, ``fingerprint``).

    ``fingerprint``: what the steps belong to (the product's identity and its data); a
    step of another one raises InputFileError naming its file. Each step is written
    atomically as soon as it is solved, so an interrupted fit loses at most the step it
    was solving."""

    def __init__(self, folder, fingerprint: str):
        self.folder, self.fingerprint = Path(folder), str(fingerprint)
        self.steps: dict = {}
        for p in sorted(self.folder.glob("step_*.npz")) if self.folder.is_dir() else ():
            s = io.load_npz(p, hint="use --force to start the fit again")
            if str(s.get("fingerprint", "")) != self.fingerprint:
                raise InputFileError(
                    f"{p} is an outer step of another component map-making (other settings "
                    f"or another simulation); use --force to start the fit again")
            self.steps[str(s["key"])] = s
        self.loaded = len(self.steps)

    @staticmethod
    def key(beta_d=None, mixing=None) -> str | None:
        """SHA-1 of what one solve is given (β_d, or the mixing matrices); None for what
        is neither a number, an array nor a list of arrays."""
        h = hashlib.sha1()
        try:
            if mixing is None:
                h.update(b"beta" + np.ascontiguousarray(beta_d, np.float64).tobytes())
            else:
                Ws = [mixing] if isinstance(mixing, np.ndarray) else list(mixing)
                for W in Ws:
                    h.update(b"W" + np.ascontiguousarray(W, np.float64).tobytes())
        except (TypeError, ValueError):
            return None
        return h.hexdigest()

    def __contains__(self, key) -> bool:
        return key in self.steps

    def __getitem__(self, key) -> dict:
        return self.steps[key]

    def save(self, key: str, x, chi2: float, niter: int, converged: bool, seconds: float,
             mixing) -> Path:
        arrays = dict(key=np.array(key), fingerprint=np.array(self.fingerprint),
                      x=np.asarray(x, np.float64), chi2=np.array(float(chi2)),
                      niter=np.array(int(niter)), converged=np.array(bool(converged)),
                      seconds=np.array(float(seconds)),
                      **{f"W{k}": np.asarray(W, np.float64) for k, W in enumerate(mixing)})
        path = io.save_npz(self.folder / f"step_{len(self.steps):03d}.npz", **arrays)
        self.steps[key] = arrays
        return path

    def mixing(self, key) -> list:
        s = self.steps[key]
        return [s[f"W{k}"] for k in range(sum(1 for n in s if n.startswith("W")))]

"""Writing a reconstruction: maps, residuals, masks, convergence, metadata and figures.

Files in the output folder (all written atomically):

* ``maps.fits``: nrec × (I, Q, U) columns ``I_<ν>GHz`` … [µK_CMB], 0 outside the
  unknown pixels; ``residuals.fits`` likewise (maps − true maps) when the sky is known;
* ``coverage.fits`` (normalised), ``seenpix.fits`` (1 in the patch), ``unknown.fits``;
* ``convergence.json``: the PCG history [{iteration, residual, time}];
* ``metadata.json``: reference frequencies [GHz] and resolutions [deg] of the maps, their
  bands, the estimator, convergence, timings, residual RMS on the patch, the full
  configuration and the versions of qubic_cl and its main dependencies;
* ``maps.png`` (input / output / residual gnomonic views of I, Q, U), ``convergence.png``,
  ``residual_profile.png`` (residual RMS vs distance from the patch centre).
"""
from __future__ import annotations

import json
from pathlib import Path

import healpy as hp
import numpy as np

__all__ = ["reconstruction_files", "write_reconstruction", "versions"]


def reconstruction_files(out) -> list:
    out = Path(out)
    return [out / n for n in ("maps.fits", "residuals.fits", "coverage.fits", "seenpix.fits",
                              "unknown.fits", "convergence.json", "metadata.json", "maps.png",
                              "convergence.png", "residual_profile.png")]


def versions() -> dict:
    import h5py
    import pyopencl
    import scipy

    from .. import __version__
    from ..device import get_device
    return dict(qubic_cl=__version__, numpy=np.__version__, scipy=scipy.__version__,
                healpy=hp.__version__, pyopencl=pyopencl.VERSION_TEXT, h5py=h5py.__version__,
                device=get_device().name)


def _columns(nus):
    return [f"{s}_{nu / 1e9:.4f}GHz" for nu in nus for s in "IQU"]


def residual_rms(rec) -> list | None:
    if rec.residuals is None:
        return None
    r = rec.residuals[..., rec.seenpix]
    return np.sqrt(np.mean(r ** 2, axis=-1)).tolist()


def write_reconstruction(rec, cfg, out, figures: bool = True) -> list:
    from .. import io, plots
    from ..scanning import patch_summary
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    nrec = rec.maps.shape[0]
    written = [io.save_map(out / "maps.fits", rec.maps.reshape(3 * nrec, -1),
                           column_names=_columns(rec.nus), column_units="uK_CMB")]
    if rec.residuals is not None:
        written.append(io.save_map(out / "residuals.fits", rec.residuals.reshape(3 * nrec, -1),
                                   column_names=_columns(rec.nus), column_units="uK_CMB"))
    written += [io.save_map(out / "coverage.fits", rec.coverage),
                io.save_map(out / "seenpix.fits", rec.seenpix.astype(np.float32)),
                io.save_map(out / "unknown.fits", rec.unknown.astype(np.float32))]
    write_json = lambda name, obj: io.save_text(out / name, json.dumps(obj, indent=2))  # noqa: E731
    written.append(write_json("convergence.json", rec.history))
    patch = patch_summary(rec.coverage, cfg.mapmaking.coverage_cut)
    meta = dict(nus_GHz=(rec.nus / 1e9).tolist(), fwhm_deg=np.degrees(rec.fwhm).tolist(),
                bands=rec.bands.tolist(), estimator=rec.estimator,
                convolution=cfg.mapmaking.convolution, converged=rec.converged,
                niter=rec.niter, timings=rec.timings, residual_rms_patch=residual_rms(rec),
                patch=dict(center_galactic=list(patch["center_galactic"]),
                           radius_deg=patch["radius"], fsky=patch["fsky"]),
                outside_unknowns="0", config=cfg.to_dict(), versions=versions())
    written.append(write_json("metadata.json", meta))
    if figures:
        center = patch["center_galactic"]
        if rec.true_maps is not None:
            written.append(plots.plot_maps(out / "maps.png", rec.true_maps, rec.maps, center,
                                           nus=rec.nus, mask=rec.seenpix))
        written.append(plots.plot_convergence(out / "convergence.png", rec.history,
                                              tol=cfg.mapmaking.tol))
        if rec.residuals is not None:
            prof = plots.radial_profile(rec.residuals, center, mask=rec.unknown, nbins=20,
                                        rmax=40.0)
            written.append(plots.plot_radial_profile(out / "residual_profile.png",
                                                     {rec.estimator: prof}))
    return written

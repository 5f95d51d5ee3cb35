"""Figures of the map-making and analysis results, one module per kind of figure:

* :mod:`.maps` — gnomonic views of input, output and residual IQU sub-band maps; residual
  RMS radial profiles;
* :mod:`.convergence` — PCG residual against iteration and time;
* :mod:`.cmm` — the outer steps of a component map-making fit (β_d, profile χ²);
* :mod:`.spectra` — BB spectra of maps; debiased cross-spectra against a model;
* :mod:`.triangle` — posterior triangle plot, with a Fisher forecast over it;
* :mod:`.correlations` — correlation matrices, noise C(θ);
* :mod:`.base` — what they share: figure creation, atomic PNG save, GHz labels.

Conventions: maps ``(nrec, 3, npix)`` (I, Q, U) in µK_CMB, HEALPix RING, galactic;
``center`` = (lon, lat) galactic in degrees; angular distances in degrees.

Every ``plot_*`` function draws on a :class:`matplotlib.figure.Figure` rendered by the Agg
canvas (no pyplot, no display, the global backend untouched), writes the PNG atomically
(temporary file in the destination folder, then ``os.replace``) and returns its path.
The numbers they draw come from elsewhere (e.g. the radial profiles from
:func:`qubic_cl.mapmaking.profiles.radial_profile`).
"""
from .cmm import plot_beta_history
from .convergence import plot_convergence
from .correlations import (
    plot_angular_correlation,
    plot_band_correlation_matrix,
    plot_correlation_matrix,
)
from .maps import plot_maps, plot_radial_profile
from .reconstruction import plot_reconstruction
from .scan import plot_scan
from .spectra import plot_bb_data_model, plot_bb_spectra
from .triangle import plot_triangle

__all__ = ["plot_angular_correlation", "plot_band_correlation_matrix", "plot_bb_data_model",
           "plot_bb_spectra", "plot_beta_history", "plot_convergence",
           "plot_correlation_matrix", "plot_maps", "plot_radial_profile",
           "plot_reconstruction", "plot_scan", "plot_triangle"]

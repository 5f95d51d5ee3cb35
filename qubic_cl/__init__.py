"""qubic_cl: matrix-free OpenCL acquisition operator and map-maker for QUBIC
bolometric-interferometry spectral imaging.

Conventions: maps ``(3, npix)`` (I, Q, U) in µK_CMB, HEALPix RING, galactic; TOD
``(ndet, nsamp)`` in W; frequencies in Hz; angles in degrees in pointings.
"""
__version__ = "0.1.0"

from .config import SimulationConfig
from .device import get_device, list_devices
from .end_to_end import simulate_and_reconstruct
from .instrument.bands import SubBands, compute_freq, sub_bands
from .instrument.geometry import focal_plane, horn_array
from .instrument.instrument import QubicInstrument
from .mapmaking.files import load_reconstruction, write_reconstruction
from .mapmaking.pipeline import reconstruct
from .noise import noise_sigma, noise_tod
from .operators.acquisition import (
                                    Acquisition,
                                    DualBandOperator,
                                    dual_band_operator,
                                    polychromatic_acquisition,
)
from .operators.invn import InvN
from .pointing import Pointing
from .scanning import repeat_pointing, sweeping_pointing
from .simulation import load_simulation, run_simulation, write_simulation

__all__ = ["Acquisition", "DualBandOperator", "InvN", "Pointing", "QubicInstrument",
           "SimulationConfig", "SubBands", "compute_freq", "dual_band_operator",
           "focal_plane", "get_device", "horn_array", "list_devices", "load_reconstruction",
           "load_simulation", "noise_sigma", "noise_tod", "polychromatic_acquisition",
           "reconstruct", "repeat_pointing", "run_simulation", "simulate_and_reconstruct",
           "sub_bands", "sweeping_pointing", "write_reconstruction", "write_simulation"]

"""Simulation: pointing, sky, TOD and noise of a configuration (``run``), and the files
of a simulation folder (``files``)."""
from .files import SimulationData, load_simulation, output_files, write_simulation
from .run import DETECTOR_CHUNK, BandSimulation, Simulation, estimate, run_simulation

__all__ = ["DETECTOR_CHUNK", "BandSimulation", "Simulation", "SimulationData", "estimate",
           "load_simulation", "output_files", "run_simulation",
           "write_simulation"]

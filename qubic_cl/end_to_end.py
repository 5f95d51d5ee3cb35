"""The simulate → reconstruct chain in memory: one call for a test, a Monte-Carlo
realisation or a validation script."""
from __future__ import annotations

from .mapmaking.pipeline import Reconstruction, reconstruct
from .simulation import Simulation, run_simulation

__all__ = ["simulate_and_reconstruct"]


def _quiet(*args, **kwargs):
    pass


def simulate_and_reconstruct(cfg, progress: bool = False, log=None,
                             checkpoint=None) -> tuple[Simulation, Reconstruction]:
    """Simulate ``cfg`` (a SimulationConfig), then reconstruct its maps from the
    simulated TOD, noise σ and true band maps (exact zeros for a noise-only sky).

    progress : show progress bars; log : callable for the stage messages (default:
    silent); checkpoint : path of the PCG state file (resumed if present).
    Returns (Simulation, Reconstruction).
    """
    log = log or _quiet
    sim = run_simulation(cfg, progress=progress, log=log)
    rec = reconstruct(cfg, sim.pointing, sim.tods(), sim.true_maps(), checkpoint=checkpoint,
                      progress=progress, log=log)
    return sim, rec

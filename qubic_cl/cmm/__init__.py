"""Component map-making (CMM): the mixing matrix of CMB and dust, the exact
preconditioner blocks of a mixing acquisition, the component solve at a fixed mixing,
the fits of a β_d constant over the patch, of a β_d map and of a blind dust column,
with external (Planck-like) maps (docs/cmm.md)."""
from .blocks import component_blocks, subfrequency_acquisition, subfrequency_blocks
from .external import ExternalChannel
from .fits import fit_beta_map, fit_blind
from .mixing import BETA_RANGE, COMPONENTS, check_beta, check_components, mixing_matrix
from .results import BetaFit, ComponentSolution, FitStep
from .solver import ComponentMapMaker
from .spatial import PixelMixing, beta_regions, mixing_regions

__all__ = ["BETA_RANGE", "COMPONENTS", "BetaFit", "ComponentMapMaker", "ComponentSolution",
           "ExternalChannel", "FitStep", "PixelMixing", "beta_regions", "check_beta",
           "check_components", "component_blocks", "fit_beta_map", "fit_blind",
           "mixing_matrix", "mixing_regions", "subfrequency_acquisition",
           "subfrequency_blocks"]

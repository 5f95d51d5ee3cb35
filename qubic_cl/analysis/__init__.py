"""Analysis: NaMaster spectra, covariances, likelihood and sampling, the noise
Monte-Carlo and the four-case forecast (spec 8).

Each module adds its public names below (one import statement per module)."""
from .cases import (
    CASES,
    PAPER_ORDER,
    PAPER_SIGMA_R,
    Case,
    case_config,
    check_nrec,
    fiducial,
    paper_config,
    parameter_config,
    small_config,
)
from .correlations import (
    angular_correlation,
    band_correlation_matrix,
    band_labels,
    first_zero_crossing,
)
from .covmat import (
    PAPER_FSKY,
    InverseCovariance,
    check_sizes,
    cholesky,
    covariance,
    data_vector,
    noise_covariance,
    positive_spectra,
    sample_variance_covariance,
    spectra_covariance,
)
from .fisher_matrix import FisherResult, fisher
from .forecast import run_forecast
from .likelihood import GaussianLikelihood, SampleResult, sample
from .model import PARAM_DEFAULTS, PARAM_NAMES, SkyModel, reference_ell_eff, tophat_windows
from .montecarlo import (
    check_output_folder,
    load_realizations,
    noise_config,
    noise_maps,
    realization_seeds,
    run_noise_realizations,
)
from .noise_budget import noise_budget, write_noise_budget
from .noise_study import neighbour_correlation, noise_characterisation
from .priors import Parameter, ParameterSet
from .report import write_report
from .spectra import (
    Binning,
    CrossSpectra,
    effective_fsky,
    full_from_upper,
    make_mask,
    spectrum_pairs,
    upper_triangle,
)

__all__ = ["CASES", "PAPER_FSKY", "PAPER_ORDER", "PAPER_SIGMA_R", "PARAM_DEFAULTS", "PARAM_NAMES",
           "Binning", "Case", "CrossSpectra", "FisherResult", "GaussianLikelihood",
           "InverseCovariance", "Parameter",
           "ParameterSet", "SampleResult", "SkyModel", "angular_correlation",
           "band_correlation_matrix", "band_labels", "case_config", "check_nrec",
           "check_output_folder", "check_sizes", "cholesky", "covariance", "data_vector",
           "effective_fsky", "fiducial", "first_zero_crossing", "fisher", "full_from_upper",
           "load_realizations", "make_mask", "neighbour_correlation", "noise_characterisation",
           "noise_budget", "noise_config", "noise_covariance", "noise_maps", "paper_config",
           "parameter_config", "positive_spectra",
           "realization_seeds", "reference_ell_eff", "run_forecast", "run_noise_realizations",
           "sample", "sample_variance_covariance", "small_config", "spectra_covariance",
           "spectrum_pairs", "tophat_windows", "upper_triangle", "write_noise_budget",
           "write_report"]

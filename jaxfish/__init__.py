"""jaxfish: differentiable, batched simulation and fitting of adaptive internal-model
tracking in the weakly electric fish *Eigenmannia virescens*.

Importing jaxfish changes no global setting: JAX's precision, its devices and
`XLA_FLAGS` stay the user's. jaxfish computes in float64 by default, so call
`jaxfish.configure()` (64-bit mode, one CPU device per core, XLA CPU tuning) right after
import, or set `jax.config.update("jax_enable_x64", True)` yourself; float64 asked for with
64-bit mode off is an error, never a silent float32 result.
"""

from typing import TYPE_CHECKING

# The public names are imported on first use (PEP 562), so that `import jaxfish` and the
# command line's `--help` do not wait for JAX. The imports below are the one list of them:
# type checkers and the API docs read them as they are, and `_lazy` reads them from this
# file for the import at run time.
if TYPE_CHECKING:
    from ._blocks import (
        DampedOscillator as DampedOscillator,
        SecondOrderPathway as SecondOrderPathway,
    )
    from ._config import configure as configure
    from ._control import to_control as to_control
    from ._data.bode_csv import BodeData as BodeData, load_bode_csv as load_bode_csv
    from ._data.limbs import (
        LIMBS_FREQ_HZ as LIMBS_FREQ_HZ,
        LimbsBatch as LimbsBatch,
        LimbsRecord as LimbsRecord,
        load_limbs as load_limbs,
        stack_limbs as stack_limbs,
    )
    from ._fit.compare import (
        ADAPTIVE_MODELS as ADAPTIVE_MODELS,
        COMPARE_MODELS as COMPARE_MODELS,
        ComparisonData as ComparisonData,
        ModelComparison as ModelComparison,
        ModelScores as ModelScores,
        compare_models as compare_models,
        comparison_data as comparison_data,
    )
    from ._fit.diagnostics import (
        FitStatus as FitStatus,
        open_loop_uncertainty as open_loop_uncertainty,
    )
    from ._fit.imp import (
        IMP_VARIANTS as IMP_VARIANTS,
        ImpFit as ImpFit,
        bootstrap_imp as bootstrap_imp,
        fit_imp as fit_imp,
    )
    from ._fit.open_loop import (
        OpenLoopFit as OpenLoopFit,
        fit_open_loop as fit_open_loop,
        open_loop_response as open_loop_response,
    )
    from ._fit.statistics import (
        PairedComparison as PairedComparison,
        common_datasets as common_datasets,
        paired_comparison as paired_comparison,
    )
    from ._fit.sum_of_sines_model import (
        SUM_OF_SINES_PARAMETERS as SUM_OF_SINES_PARAMETERS,
        SumOfSinesFit as SumOfSinesFit,
        fit_sum_of_sines_model as fit_sum_of_sines_model,
    )
    from ._fit.time_domain import (
        TimeDomainFit as TimeDomainFit,
        bootstrap_time_domain as bootstrap_time_domain,
        fit_time_domain as fit_time_domain,
        record_trials as record_trials,
        time_domain_cost as time_domain_cost,
    )
    from ._frequency import (
        closed_loop_matrix as closed_loop_matrix,
        frequency_response as frequency_response,
        spectral_abscissa as spectral_abscissa,
    )
    from ._identifier import AdaptiveIdentifier as AdaptiveIdentifier
    from ._interfaces import (
        AbstractIdentifier as AbstractIdentifier,
        AbstractInternalModel as AbstractInternalModel,
    )
    from ._loewner import (
        LoewnerModel as LoewnerModel,
        LoewnerStatus as LoewnerStatus,
        loewner as loewner,
    )
    from ._margins import (
        StabilityMargins as StabilityMargins,
        stability_margins as stability_margins,
    )
    from ._model import Loop as Loop, TrackingModel as TrackingModel
    from ._multisine import (
        MultiOscillator as MultiOscillator,
        MultiSineIdentifier as MultiSineIdentifier,
    )
    from ._normalized import NormalizedIdentifier as NormalizedIdentifier
    from ._options import (
        RK4 as RK4,
        DecaySettings as DecaySettings,
        InitialState as InitialState,
        MetricSettings as MetricSettings,
        OptimizerSettings as OptimizerSettings,
        ParameterBox as ParameterBox,
        RunSettings as RunSettings,
        SearchSettings as SearchSettings,
    )
    from ._pade import PadeDelay as PadeDelay
    from ._pll import PLLIdentifier as PLLIdentifier
    from ._simulate import (
        SolverError as SolverError,
        Trajectory as Trajectory,
        simulate as simulate,
    )
    from ._simulate_identifier import (
        IdentifierTrajectory as IdentifierTrajectory,
        simulate_identifier as simulate_identifier,
    )
    from ._stability.floquet import identifier_floquet_rate as identifier_floquet_rate
    from ._stability.maps import (
        StabilityMap as StabilityMap,
        spectral_abscissa_batched as spectral_abscissa_batched,
        stability_map as stability_map,
    )
    from ._stability.monte_carlo import (
        MONTE_CARLO_RANGES as MONTE_CARLO_RANGES,
        monte_carlo_stability as monte_carlo_stability,
    )
    from ._stability.monte_carlo_result import (
        MonteCarloResult as MonteCarloResult,
        fit_decay_rate as fit_decay_rate,
    )
    from ._stability.worst_case import (
        PointCheck as PointCheck,
        WorstCaseResult as WorstCaseResult,
        worst_case_search as worst_case_search,
    )
    from ._stimulus import (
        AbstractStimulus as AbstractStimulus,
        Sine as Sine,
        SumOfSines as SumOfSines,
    )
    from ._sum_of_sines import (
        LIMBS_STIMULUS_HZ as LIMBS_STIMULUS_HZ,
        fit_sum_of_sines as fit_sum_of_sines,
        limbs_stimulus as limbs_stimulus,
        load_shuttle as load_shuttle,
        log_complex_cost as log_complex_cost,
        spectral_response as spectral_response,
        sum_of_sines_response as sum_of_sines_response,
    )
    from ._sweep.grid import Grid as Grid, grid as grid
    from ._sweep.runge_kutta import SweepStatus as SweepStatus
    from ._sweep.sweep import (
        SweepResult as SweepResult,
        sweep as sweep,
        sweep_to_parquet as sweep_to_parquet,
    )
    from ._version import __version__ as __version__


from ._lazy import attach as _attach

__getattr__, __dir__ = _attach(__name__, __file__)
del TYPE_CHECKING  # not a public name

"""jaxfish: differentiable, batched simulation and fitting of adaptive internal-model
tracking in the weakly electric fish *Eigenmannia virescens*.

Importing jaxfish turns on JAX's 64-bit mode (`jax_enable_x64`): the models are
validated in float64, and float32 stays available through `dtype=` arguments. If JAX has
not started yet, it also exposes one CPU device per core (`jax_num_cpu_devices`), which
`jf.sweep` shards over, and turns on XLA's CPU multi-output fusion (`XLA_FLAGS`); set
`JAXFISH_NUM_CPU_DEVICES=1` or `JAXFISH_XLA_TUNING=0` (or start JAX first) to opt out.
"""

__version__ = "0.1.0"

import os as _os

import jax as _jax

_jax.config.update("jax_enable_x64", True)


def _jax_started() -> bool:
    try:
        from jax._src.xla_bridge import backends_are_initialized
    except ImportError:  # pragma: no cover - private API moved: assume not started
        return False
    return backends_are_initialized()


def _configure_jax() -> None:
    """Before JAX starts: one CPU device per core (sweeps shard over them), and XLA CPU
    options for batched Runge-Kutta steps: multi-output fusion, which computes the many
    outputs of a step in shared loops instead of recomputing shared terms per output
    (1.6x faster sweeps here), and 512-bit vectors. `JAXFISH_NUM_CPU_DEVICES` and
    `JAXFISH_XLA_TUNING=0` opt out."""
    if _jax_started():
        return
    if _jax.config.jax_num_cpu_devices == -1 and "device_count" not in _os.environ.get(
        "XLA_FLAGS", ""
    ):
        count = int(_os.environ.get("JAXFISH_NUM_CPU_DEVICES", len(_os.sched_getaffinity(0))))
        if count > 1:
            _jax.config.update("jax_num_cpu_devices", count)
    if _os.environ.get("JAXFISH_XLA_TUNING", "1") != "0":
        _os.environ["XLA_FLAGS"] = _tuned_xla_flags(_os.environ.get("XLA_FLAGS", ""))


def _tuned_xla_flags(flags: str) -> str:
    option = "xla_cpu_use_multi_output_fusion"
    key = "--xla_backend_extra_options="
    if option not in flags:
        flags = (
            flags.replace(key, f"{key}{option},", 1) if key in flags else f"{flags} {key}{option}"
        )
    if "xla_cpu_prefer_vector_width" not in flags:
        # Full-width AVX-512 vectors where the CPU has them (ignored elsewhere): 1.3x.
        flags += " --xla_cpu_prefer_vector_width=512"
    return flags.strip()


_configure_jax()

from ._assumptions import identifier_floquet_rate as identifier_floquet_rate
from ._blocks import DampedOscillator as DampedOscillator, SecondOrderPathway as SecondOrderPathway
from ._bode_data import BodeData as BodeData, load_bode_csv as load_bode_csv
from ._fit_imp import (
    IMP_VARIANTS as IMP_VARIANTS,
    ImpFit as ImpFit,
    bootstrap_imp as bootstrap_imp,
    fit_imp as fit_imp,
)
from ._fit_open_loop import (
    OpenLoopFit as OpenLoopFit,
    fit_open_loop as fit_open_loop,
    open_loop_response as open_loop_response,
)
from ._fit_time import (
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
from ._gauss_newton import open_loop_uncertainty as open_loop_uncertainty
from ._grid import Grid as Grid, grid as grid
from ._identifier import AdaptiveIdentifier as AdaptiveIdentifier
from ._limbs import (
    LIMBS_FREQ_HZ as LIMBS_FREQ_HZ,
    LimbsBatch as LimbsBatch,
    LimbsRecord as LimbsRecord,
    load_limbs as load_limbs,
    stack_limbs as stack_limbs,
)
from ._model import TrackingModel as TrackingModel
from ._monte_carlo import (
    MONTE_CARLO_RANGES as MONTE_CARLO_RANGES,
    monte_carlo_stability as monte_carlo_stability,
)
from ._monte_carlo_result import (
    MonteCarloResult as MonteCarloResult,
    fit_decay_rate as fit_decay_rate,
)
from ._pade import PadeDelay as PadeDelay
from ._simulate import Trajectory as Trajectory, simulate as simulate
from ._stability import (
    StabilityMap as StabilityMap,
    spectral_abscissa_batched as spectral_abscissa_batched,
    stability_map as stability_map,
)
from ._stimulus import AbstractStimulus as AbstractStimulus, Sine as Sine, SumOfSines as SumOfSines
from ._sum_of_sines import (
    LIMBS_STIMULUS_HZ as LIMBS_STIMULUS_HZ,
    fit_sum_of_sines as fit_sum_of_sines,
    limbs_stimulus as limbs_stimulus,
    load_shuttle as load_shuttle,
    log_complex_cost as log_complex_cost,
    spectral_response as spectral_response,
    sum_of_sines_response as sum_of_sines_response,
)
from ._sweep import SweepResult as SweepResult, sweep as sweep
from ._worst_case import worst_case_search as worst_case_search

"""Raw trials for the time-domain fit: checks, mean removal, refuge splines, NaN masks."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from .._data.limbs import LimbsRecord
from .._scaling import power_of_two
from .._validation import check_positive, is_concrete
from .time_model import periodic_spline

_MIN_SAMPLES = 8


class TrialData(eqx.Module):
    """Trials ready for `periodic_response`, with a leading dataset axis N.

    `ts` (S+1,) knots (the last closes the period); `coeffs` four (S, N, trials) spline
    coefficient arrays of the refuge; `fish` (N, trials, S) mean-removed fish position, 0 where
    NaN; `mask` (N, trials, S) valid samples; `scale` (N,) `sqrt(sum fish^2)` over them.
    """

    ts: Float[Array, " S1"]
    coeffs: tuple
    fish: Float[Array, "N trials S"]
    mask: Bool[Array, "N trials S"]
    scale: Float[Array, " N"]
    batched: bool = eqx.field(static=True)

    def arrays(self):
        """`(ts, coeffs, fish, mask, scale)`."""
        return self.ts, self.coeffs, self.fish, self.mask, self.scale


def _as_trials(name, x):
    if isinstance(x, (str, bytes)) or x is None:
        raise TypeError(f"{name} must be a real array of positions, got {x!r:.60}")
    if not is_concrete(x):
        raise TypeError(
            f"{name} must be concrete data (not traced): the refuge spline and the "
            "masks are computed with numpy/scipy"
        )
    try:
        v = np.asarray(x)
    except (TypeError, ValueError) as err:
        raise TypeError(f"{name} must be a real array of positions ({err})") from err
    if v.dtype == np.bool_ or not (
        np.issubdtype(v.dtype, np.floating) or np.issubdtype(v.dtype, np.integer)
    ):
        raise TypeError(f"{name} must be real-valued, got dtype {v.dtype}")
    if v.ndim not in (2, 3) or v.size == 0:
        raise ValueError(f"{name} must have shape (trials, S) or (N, trials, S), got {v.shape}")
    return v.astype(np.float64)


def prepare_trials(fish_x, refuge_x, sample_hz: float) -> TrialData:
    """Check and prepare (trials, S) or (N, trials, S) fish and refuge positions."""
    fish, refuge = _as_trials("fish_x", fish_x), _as_trials("refuge_x", refuge_x)
    if fish.shape != refuge.shape:
        raise ValueError(
            f"fish_x {fish.shape} and refuge_x {refuge.shape} must have the same "
            "shape (trials, samples)"
        )
    if fish.shape[-1] < _MIN_SAMPLES:
        raise ValueError(
            f"fish_x needs at least {_MIN_SAMPLES} samples per trial, got {fish.shape[-1]}"
        )
    check_positive("sample_hz", sample_hz)
    if np.ndim(sample_hz) != 0:
        raise ValueError(f"sample_hz must be a number, got {sample_hz!r}")
    if not np.all(np.isfinite(refuge)):
        raise ValueError("refuge_x must be finite (NaN or inf found)")
    if np.any(np.isinf(fish)):
        raise ValueError("fish_x must not contain inf (NaN marks a missing sample)")
    batched = fish.ndim == 3
    fish, refuge = (fish, refuge) if batched else (fish[None], refuge[None])
    mask = np.isfinite(fish)
    counts = mask.sum(axis=(1, 2))
    if np.any(counts < _MIN_SAMPLES):
        raise ValueError(
            f"fish_x: dataset {int(np.argmin(counts))} has only {int(counts.min())} non-NaN samples"
        )
    # Per-trial means over the valid samples (all-NaN padding rows stay masked).
    valid = np.maximum(mask.sum(axis=-1, keepdims=True), 1)
    fish_mean = np.where(mask, fish, 0.0).sum(axis=-1, keepdims=True) / valid
    fish = np.where(mask, fish - fish_mean, 0.0)
    refuge = refuge - refuge.mean(axis=-1, keepdims=True)
    # The loop is linear and the cost relative, so the fit does not depend on the unit of
    # the positions: divide each dataset by a power of two of its size (exact), so that
    # positions of 1e-300 or 1e300 neither underflow nor overflow when squared.
    unit = power_of_two(np.max(np.abs(refuge), axis=(1, 2), keepdims=True))
    fish, refuge = fish / unit, refuge / unit
    scale = np.sqrt(np.sum(fish**2, axis=(1, 2)))
    if np.any(scale == 0):
        raise ValueError("fish_x is constant in some dataset: nothing to fit")
    ts, coeffs = periodic_spline(refuge, float(sample_hz))
    coeffs = tuple(jnp.asarray(c) for c in coeffs)
    return TrialData(
        jnp.asarray(ts), coeffs, jnp.asarray(fish), jnp.asarray(mask), jnp.asarray(scale), batched
    )


def record_trials(record: LimbsRecord, *, clean: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """`(fish_x, refuge_x)` (trials, S) of a LIMBS record.

    With `clean=True` (default) only the trials kept after the lab's outlier removal
    (`fish_x_clean`, from which `cp` was estimated) are returned, each with the refuge row of
    the raw trial it equals; without clean trials in the file, all trials.
    """
    if not isinstance(record, LimbsRecord):
        raise TypeError(f"record must be a jf.LimbsRecord, got {type(record).__name__}")
    if not clean or record.fish_x_clean is None or record.fish_x_clean.size == 0:
        return record.fish_x, record.refuge_x
    raw = record.fish_x
    rows = []
    for i, trial in enumerate(record.fish_x_clean):
        same = np.all((raw == trial) | (np.isnan(raw) & np.isnan(trial)), axis=1)
        if not np.any(same):
            raise ValueError(
                f"record {record.fish} at {record.lux} lx: clean trial {i} is not "
                "one of the raw trials fish_x"
            )
        rows.append(int(np.argmax(same)))
    return record.fish_x[rows], record.refuge_x[rows]

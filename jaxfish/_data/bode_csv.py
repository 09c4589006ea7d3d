"""Closed-loop gain/phase data (a Bode table): the `BodeData` module and its CSV reader."""

from __future__ import annotations

import csv
import io
import os
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .._validation import as_float_array, check_finite, check_positive, is_concrete
from .limbs import LimbsBatch, LimbsRecord

__all__ = ["BodeData", "load_bode_csv"]

_REQUIRED = ("freq_hz", "gain", "phase_deg")
_OPTIONAL = ("gain_sd", "phase_sd_deg")


def _optional_array(name):
    convert = as_float_array(name)
    return lambda x: None if x is None else convert(x)


class BodeData(eqx.Module):
    """Closed-loop responses `r1 -> y` at F frequencies, for one dataset or a batch of N.

    The response is `gain * exp(1j * deg2rad(phase_deg))` (negative phase = fish lags).

    **Arguments:**

    - `freq_hz`: (F,) distinct frequencies in Hz, > 0.
    - `gain`: (F,) or (N, F) gains, > 0.
    - `phase_deg`: same shape as `gain`, degrees.
    - `gain_sd`, `phase_sd_deg`: optional standard deviations (same shape, > 0); a fit then
        weights `log(gain)` residuals by `gain / gain_sd` and phase residuals by
        `1 / deg2rad(phase_sd_deg)`.
    - `source`: where the numbers came from (text, for reports).
    """

    freq_hz: Float[Array, " F"] = eqx.field(converter=as_float_array("freq_hz"))
    gain: Float[Array, "*N F"] = eqx.field(converter=as_float_array("gain"))
    phase_deg: Float[Array, "*N F"] = eqx.field(converter=as_float_array("phase_deg"))
    gain_sd: Float[Array, "*N F"] | None = eqx.field(
        default=None, converter=_optional_array("gain_sd")
    )
    phase_sd_deg: Float[Array, "*N F"] | None = eqx.field(
        default=None, converter=_optional_array("phase_sd_deg")
    )
    source: str = eqx.field(default="", static=True)

    def __check_init__(self):
        f = self.freq_hz
        if f.ndim != 1 or f.shape[0] == 0:
            raise ValueError(f"freq_hz must be a non-empty 1-D array, got shape {f.shape}")
        check_positive("freq_hz", f)
        if is_concrete(f) and np.unique(np.asarray(f)).size != f.shape[0]:
            raise ValueError("freq_hz must not repeat a frequency")
        if self.gain.ndim not in (1, 2) or self.gain.shape[-1] != f.shape[0]:
            raise ValueError(
                f"gain must have shape ({f.shape[0]},) or (N, {f.shape[0]}) to match "
                f"freq_hz, got {self.gain.shape}"
            )
        check_positive("gain", self.gain)
        for name in ("phase_deg",) + _OPTIONAL:
            value = getattr(self, name)
            if value is not None and value.shape != self.gain.shape:
                raise ValueError(
                    f"{name} must have the shape of gain {self.gain.shape}, got {value.shape}"
                )
        check_finite("phase_deg", self.phase_deg)
        for name in _OPTIONAL:
            if getattr(self, name) is not None:
                check_positive(name, getattr(self, name))

    @property
    def response(self):
        """Complex closed-loop response, shape of `gain`."""
        # Explicit complex construction keeps this valid under strict dtype promotion.
        return jnp.exp(jax.lax.complex(jnp.log(self.gain), jnp.deg2rad(self.phase_deg)))

    @classmethod
    def from_limbs(cls, data: LimbsRecord | LimbsBatch) -> BodeData:
        """The LIMBS closed-loop gain/phase (`gainMeanClean`, `phaseMeanClean`) of a record (F,)
        or batch (N, F), for demonstrations. These are **sum-of-sines** responses, not the
        single-sine data of the paper's Fig. 3B; no standard deviations are stored."""
        if not isinstance(data, (LimbsRecord, LimbsBatch)):
            raise TypeError(
                f"data must be a jf.LimbsRecord or jf.LimbsBatch, got {type(data).__name__}"
            )
        if isinstance(data, LimbsRecord):
            source = f"LIMBS {data.fish} {data.lux:g} lx (sum-of-sines gainMeanClean)"
        else:
            source = f"LIMBS batch of {len(data)} datasets (sum-of-sines gainMeanClean)"
        return cls(data.freq_hz, data.gain, data.phase_deg, source=source)


def load_bode_csv(path: str | os.PathLike) -> BodeData:
    """Read a Bode table: a CSV file with a header row naming the columns.

    Required columns `freq_hz`, `gain`, `phase_deg`; optional `gain_sd`, `phase_sd_deg`
    (standard deviations). Other columns are ignored; blank lines and lines starting with `#`
    are skipped. Column names are case-insensitive.

    **Arguments:**

    - `path`: the CSV file.

    **Returns:**

    A [`jaxfish.BodeData`][] with `(F,)` arrays (one dataset).

    **Raises:**

    `FileNotFoundError` if `path` does not exist; `ValueError` naming the file for anything
    else: not a text CSV, missing columns, rows of the wrong length, non-numeric, NaN or
    infinite entries, frequencies or gains <= 0, repeated frequencies, SDs <= 0.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"Bode CSV not found: {path}")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(f"{path} is not a text CSV file ({err.reason})") from err
    if "\x00" in text:
        raise ValueError(f"{path} is not a text CSV file (binary content)")
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise ValueError(f"{path} is empty: expected a header row {','.join(_REQUIRED)}")
    rows = list(csv.reader(io.StringIO("\n".join(lines))))
    header = [h.strip().lower() for h in rows[0]]
    missing = [c for c in _REQUIRED if c not in header]
    if missing:
        raise ValueError(f"{path}: missing column(s) {missing} in header {rows[0]}")
    if len(rows) < 2:
        raise ValueError(f"{path} has a header but no data rows")
    columns = {c: [] for c in _REQUIRED + _OPTIONAL if c in header}
    for line_no, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise ValueError(
                f"{path}: data row {line_no - 1} has {len(row)} fields, the header "
                f"has {len(header)}"
            )
        for c, values in columns.items():
            cell = row[header.index(c)].strip()
            try:
                values.append(float(cell))
            except ValueError as err:
                raise ValueError(
                    f"{path}: data row {line_no - 1}, column {c}: {cell!r} is not a number"
                ) from err
    arrays = {c: np.asarray(v) for c, v in columns.items()}
    try:
        return BodeData(**arrays, source=str(path))
    except ValueError as err:
        raise ValueError(f"{path}: {err}") from err

"""Reader for the LIMBS lab's refuge-tracking structs (`*Original.mat`).

Conventions found in the data (checked on all 52 datasets; see `tests/test_limbs.py`):

- Positions are in metres, 500 samples per trial at 25 Hz (20 s).
- `cp` is the open loop C(jw)P(jw) with `cp / (1 + cp)` = `rfft(m)[k] / rfft(shuttle)[k]` at
  the stimulus bins k = 2, 3, 5, ... 41, where `m` is the NaN-skipping mean of the cleaned trials
  `fishXClean` and `shuttle` the nominal refuge (`shuttle.mat`); numpy's `exp(-j w t)` convention,
  so a lag is a negative phase.
- The closed loop is `gain * exp(+1j * deg2rad(phase_deg))` (phase negative = fish lags).
  For doris, finn, len and ruby this equals `cp / (1 + cp)` to rounding. For hope it differs by a
  fixed per-frequency complex factor (|factor| - 1 up to 7 %, angle up to 2.6 degrees), the same for
  all 14 illuminations, so hope's `gainMeanClean`/`phaseMeanClean` were taken against a slightly
  different refuge reference; `cp` is consistent across all five fish.
- Some trials contain NaN samples (tracking dropouts); they are kept as NaN.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import scipy.io
from scipy.io.matlab import MatReadError, mat_struct

__all__ = ["LimbsBatch", "LimbsRecord", "load_limbs", "stack_limbs", "LIMBS_FREQ_HZ"]

#: The 12 stimulus frequencies (Hz) of the per-frequency arrays: 0.05 Hz times primes 2 ... 41.
#: The refuge also moves at 0.85 Hz (0.05 * 17); the files leave that component out.
LIMBS_FREQ_HZ = 0.05 * np.array([2, 3, 5, 7, 11, 13, 19, 23, 29, 31, 37, 41], dtype=np.float64)

_REQUIRED = ("luxTickActual", "fishX", "shuttleX", "cpClean", "gainMeanClean", "phaseMeanClean")


@dataclasses.dataclass(frozen=True, eq=False)
class LimbsRecord:
    """One illumination level of one fish (one entry of the struct array `fish`).

    **Fields:**

    - `fish`: fish name, from the file name (`hopeOriginal.mat` -> `"hope"`).
    - `lux`: measured illumination in lux (`luxTickActual`).
    - `freq_hz`: (12,) stimulus frequencies in Hz, [`jaxfish.LIMBS_FREQ_HZ`][].
    - `cp`: (12,) complex open-loop response C(jw)P(jw) (`cpClean`).
    - `gain`: (12,) closed-loop gain, fish vs refuge (`gainMeanClean`).
    - `phase_deg`: (12,) closed-loop phase in degrees, negative = lag (`phaseMeanClean`).
    - `fish_x`: (trials, samples) fish position in metres (`fishX`), may hold NaN dropouts.
    - `refuge_x`: (trials, samples) refuge position in metres (`shuttleX`).
    - `fish_x_clean`: (trials kept, samples) trials kept after outlier removal (`fishXClean`),
        or `None` when the file lacks them.
    - `sample_hz`: the sampling rate, 25.0 Hz (`sample_rate_hz` is its deprecated name,
        one release).
    - `lux_nominal`: the nominal illumination tick (`luxTick`), or `None`.
    - `illumination`: the illumination index (`illumination`), or `None`.
    - `conductivity`: water conductivity code (`conductivity`), or `None` (missing in finn, ruby).
    - `source`: the file the record was read from.
    """

    fish: str
    lux: float
    freq_hz: np.ndarray
    cp: np.ndarray
    gain: np.ndarray
    phase_deg: np.ndarray
    fish_x: np.ndarray
    refuge_x: np.ndarray
    fish_x_clean: np.ndarray | None = None
    sample_hz: float = 25.0
    lux_nominal: float | None = None
    illumination: int | None = None
    conductivity: float | None = None
    source: str = ""

    @property
    def duration_s(self) -> float:
        """Length of one trial in seconds."""
        return self.fish_x.shape[-1] / self.sample_hz

    @property
    def sample_rate_hz(self) -> float:
        """Deprecated name of `sample_hz` (one release)."""
        from .._options import deprecated

        deprecated("jf.LimbsRecord", "sample_rate_hz", "sample_hz", attribute=True)
        return self.sample_hz


@dataclasses.dataclass(frozen=True, eq=False)
class LimbsBatch:
    """Records stacked along a leading dataset axis N (see [`jaxfish.stack_limbs`][]).

    **Fields:** `freq_hz` (F,), `cp` (N, F) complex, `gain` (N, F), `phase_deg` (N, F),
    `fish` (N,) names, `lux` (N,) in lux.
    """

    freq_hz: np.ndarray
    cp: np.ndarray
    gain: np.ndarray
    phase_deg: np.ndarray
    fish: np.ndarray
    lux: np.ndarray

    def __len__(self) -> int:
        return self.cp.shape[0]


def load_limbs(path: str | os.PathLike) -> list[LimbsRecord]:
    """Read one LIMBS `*Original.mat` file, one record per illumination level.

    **Arguments:**

    - `path`: a MATLAB v5 file holding a struct (array) `fish` with at least the fields
        `luxTickActual`, `fishX`, `shuttleX`, `cpClean`, `gainMeanClean`, `phaseMeanClean`.

    **Returns:**

    A list of [`jaxfish.LimbsRecord`][], in the file's order.

    **Raises:**

    `FileNotFoundError` if `path` does not exist; `ValueError` naming the file if it is not a
    MATLAB file, has no variable `fish`, lacks a required field, or holds trials of unequal
    lengths (trials are stacked, never padded or cut).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"LIMBS file not found: {path}")
    if path.is_dir():
        raise ValueError(f"{path} is a directory, not a LIMBS .mat file")
    try:
        contents = scipy.io.loadmat(path, squeeze_me=True, struct_as_record=False)
    except (ValueError, TypeError, IndexError, MatReadError, NotImplementedError, OSError) as err:
        raise ValueError(f"{path} is not a readable MATLAB v5 .mat file ({err})") from err
    if "fish" not in contents:
        found = sorted(k for k in contents if not k.startswith("__"))
        raise ValueError(f"{path} has no variable 'fish' (found {found})")
    entries = _struct_entries(contents["fish"], path)
    name = path.stem.removesuffix("Original") or path.stem
    return [_record(entry, name, path, i) for i, entry in enumerate(entries)]


def stack_limbs(records_or_paths: Iterable[LimbsRecord | str | os.PathLike]) -> LimbsBatch:
    """Stack records (or the records of files) along a leading dataset axis.

    **Arguments:**

    - `records_or_paths`: [`jaxfish.LimbsRecord`][]s and/or paths of `*Original.mat` files (each
        path contributes all its records), or a single path.

    **Returns:**

    A [`jaxfish.LimbsBatch`][] with `cp`, `gain`, `phase_deg` of shape (N, F) ready for
    [`jaxfish.fit_open_loop`][].
    """
    if isinstance(records_or_paths, (str, os.PathLike)):
        records_or_paths = [records_or_paths]
    records: list[LimbsRecord] = []
    for item in records_or_paths:
        if isinstance(item, LimbsRecord):
            records.append(item)
        elif isinstance(item, (str, os.PathLike)):
            records.extend(load_limbs(item))
        else:
            raise TypeError(f"records_or_paths must hold LimbsRecords or paths, got {item!r}")
    if not records:
        raise ValueError("records_or_paths must not be empty")
    freq = records[0].freq_hz
    for r in records:
        if r.freq_hz.shape != freq.shape or not np.allclose(r.freq_hz, freq, rtol=1e-12, atol=0):
            raise ValueError(f"records_or_paths: {r.fish} at {r.lux} lx has other frequencies")
    return LimbsBatch(
        freq_hz=freq.copy(),
        cp=np.stack([r.cp for r in records]),
        gain=np.stack([r.gain for r in records]),
        phase_deg=np.stack([r.phase_deg for r in records]),
        fish=np.array([r.fish for r in records]),
        lux=np.array([r.lux for r in records], dtype=np.float64),
    )


def _struct_entries(fish: Any, path: Path) -> list[mat_struct]:
    # squeeze_me turns a 1x1 struct array into a bare mat_struct, a 1xN one into an object array.
    if isinstance(fish, mat_struct):
        return [fish]
    if isinstance(fish, np.ndarray) and fish.dtype == object and fish.size > 0:
        entries = list(fish.ravel())
        if all(isinstance(e, mat_struct) for e in entries):
            return entries
    raise ValueError(f"{path}: variable 'fish' must be a non-empty struct array, got {fish!r:.80}")


def _record(entry: mat_struct, name: str, path: Path, index: int) -> LimbsRecord:
    where = f"{path} (fish entry {index})"
    # loadmat sets a mat_struct's fields as attributes at run time, hence getattr.
    fields = set(getattr(entry, "_fieldnames"))
    missing = [f for f in _REQUIRED if f not in fields]
    if missing:
        raise ValueError(f"{where} lacks required field(s) {missing}")
    fish_x = _trials(getattr(entry, "fishX"), "fishX", where)
    refuge_x = _trials(getattr(entry, "shuttleX"), "shuttleX", where)
    if fish_x.shape != refuge_x.shape:
        raise ValueError(f"{where}: fishX {fish_x.shape} and shuttleX {refuge_x.shape} differ")
    clean = None
    if "fishXClean" in fields:
        clean = _trials(getattr(entry, "fishXClean"), "fishXClean", where, allow_empty=True)
    n_freq = LIMBS_FREQ_HZ.shape[0]
    return LimbsRecord(
        fish=name,
        lux=_scalar(getattr(entry, "luxTickActual"), "luxTickActual", where),
        freq_hz=LIMBS_FREQ_HZ.copy(),
        cp=_vector(getattr(entry, "cpClean"), "cpClean", where, n_freq, np.complex128),
        gain=_vector(getattr(entry, "gainMeanClean"), "gainMeanClean", where, n_freq, np.float64),
        phase_deg=_vector(
            getattr(entry, "phaseMeanClean"), "phaseMeanClean", where, n_freq, np.float64
        ),
        fish_x=fish_x,
        refuge_x=refuge_x,
        fish_x_clean=clean,
        lux_nominal=_optional_scalar(entry, "luxTick", where),
        illumination=_optional_int(entry, "illumination", where),
        conductivity=_optional_scalar(entry, "conductivity", where),
        source=str(path),
    )


def _trials(value: Any, field: str, where: str, allow_empty: bool = False) -> np.ndarray:
    """(trials, samples) float array from a MATLAB cell of trial vectors."""
    if isinstance(value, np.ndarray) and value.dtype == object:
        trials: Sequence[Any] = list(value.ravel())
    elif isinstance(value, np.ndarray) and value.ndim == 1 and value.size > 0:
        trials = [value]  # a 1-element cell, squeezed to its only trial
    elif isinstance(value, np.ndarray) and value.ndim == 2:
        trials = list(value)  # a numeric matrix: rows are trials
    else:
        trials = []
    try:
        rows = [np.asarray(t, dtype=np.float64).ravel() for t in trials]
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where}: {field} must hold numeric trials ({err})") from err
    if not rows:
        if allow_empty:
            return np.zeros((0, 0))
        raise ValueError(f"{where}: {field} holds no trials")
    lengths = sorted({r.shape[0] for r in rows})
    if len(lengths) > 1:
        raise ValueError(f"{where}: {field} trials have different lengths {lengths}")
    return np.stack(rows)


def _vector(value: Any, field: str, where: str, n: int, dtype: type) -> np.ndarray:
    try:
        v = np.asarray(value).astype(dtype, casting="same_kind" if dtype is np.float64 else "safe")
    except (TypeError, ValueError) as err:
        raise ValueError(f"{where}: {field} must be numeric of dtype {dtype.__name__}") from err
    v = v.ravel()
    if v.shape != (n,):
        raise ValueError(f"{where}: {field} must have {n} entries, got shape {v.shape}")
    return v


def _scalar(value: Any, field: str, where: str) -> float:
    v = np.asarray(value)
    if v.size != 1 or not np.issubdtype(v.dtype, np.number) or np.iscomplexobj(v):
        raise ValueError(f"{where}: {field} must be a real number, got {value!r:.60}")
    return float(v.ravel()[0])


def _optional_scalar(entry: mat_struct, field: str, where: str) -> float | None:
    if field not in getattr(entry, "_fieldnames"):
        return None
    return _scalar(getattr(entry, field), field, where)


def _optional_int(entry: mat_struct, field: str, where: str) -> int | None:
    v = _optional_scalar(entry, field, where)
    return None if v is None else int(v)

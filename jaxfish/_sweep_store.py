"""On-disk results of a sweep: one Parquet file per finished chunk, written atomically.

Layout of an `out` directory:

- `_manifest.json`: the fingerprint (SHA-256 of every input array and setting), the
  jaxfish version and the number of trajectories;
- `chunk-00000.parquet`, ...: one row per trajectory with the column `index` (position
  in the input batch) and the metrics of `SweepResult`; vector metrics are split into
  columns `x_final_0` ... `x_final_5`.

`pandas.read_parquet(out)` loads every finished chunk as one table (sort by `index`).
A file appears only complete (written to a temporary name, flushed, then renamed), so a
killed run leaves either a whole chunk or none, and a rerun recomputes only what is missing.
"""

from __future__ import annotations

import hashlib
import json
import os
import pathlib

import numpy as np


class SweepStore:
    def __init__(self, out, fingerprint_parts: list, writer: bool = True):
        self.writer = writer  # under jax.distributed only process 0 writes
        self.path = pathlib.Path(out)
        self.path.mkdir(parents=True, exist_ok=True)
        self.fingerprint = _digest(fingerprint_parts)
        manifest = self.path / "_manifest.json"
        if manifest.exists():
            found = json.loads(manifest.read_text()).get("fingerprint")
            if found != self.fingerprint:
                raise ValueError(
                    f"out={str(self.path)!r} holds results of a different sweep (inputs or "
                    "settings differ); use a new directory or delete it"
                )
        elif writer:
            from . import __version__

            _atomic_write(
                manifest,
                json.dumps(
                    {"fingerprint": self.fingerprint, "jaxfish": __version__}, indent=1
                ).encode(),
            )

    def _file(self, i: int) -> pathlib.Path:
        return self.path / f"chunk-{i:05d}.parquet"

    def has(self, i: int) -> bool:
        return self._file(i).exists()

    def save(self, i: int, index: np.ndarray, result: dict[str, np.ndarray]) -> None:
        if not self.writer:
            return
        import pyarrow as pa
        import pyarrow.parquet as pq

        columns = {"index": np.asarray(index, dtype=np.int64)}
        for key, value in result.items():
            value = np.asarray(value)
            if value.ndim == 1:
                columns[key] = value
            else:
                for j in range(value.shape[1]):
                    columns[f"{key}_{j}"] = value[:, j]
        # Names starting with "." or "_" are skipped by pandas/pyarrow dataset reads.
        tmp = self.path / f".{self._file(i).name}.{os.getpid()}.tmp"
        pq.write_table(pa.table(columns), tmp)
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, self._file(i))

    def load(self, i: int) -> dict[str, np.ndarray]:
        import pyarrow.parquet as pq

        table = pq.read_table(self._file(i))
        cols = {name: table.column(name).to_numpy() for name in table.column_names}
        cols.pop("index")
        out: dict[str, list] = {}
        for name in cols:
            base, _, j = name.rpartition("_")
            key = base if j.isdigit() and base else name
            out.setdefault(key, []).append(cols[name])
        return {
            k: v[0] if len(v) == 1 and k in cols else np.stack(v, axis=1) for k, v in out.items()
        }


def _digest(parts: list) -> str:
    h = hashlib.sha256()
    for p in parts:
        if isinstance(p, np.ndarray):
            h.update(str(p.dtype).encode() + str(p.shape).encode())
            h.update(np.ascontiguousarray(p).tobytes())
        else:
            h.update(repr(p).encode())
    return h.hexdigest()


def _atomic_write(path: pathlib.Path, data: bytes) -> None:
    tmp = path.parent / f".{path.name}.{os.getpid()}.tmp"
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)

"""Stability maps of the ideal loop over (k4, zeta) at seven stimulus frequencies.

Public API only (`jf.stability_map`, `jf.StabilityMap.save`). Writes the abscissa grid
(`.npz`) and prints the compile and warm timings of the 256 x 256 x 7 grid:

    python scripts/stability_maps.py [OUT_DIR]
"""

import pathlib
import sys
import time

import jax
import numpy as np

import jaxfish as jf

jf.configure()

FREQS_HZ = [0.1, 0.25, 0.55, 0.95, 1.45, 1.85, 2.05]


def main(out: pathlib.Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    axes = dict(freq_hz=FREQS_HZ, k4=np.linspace(0.0, 40.0, 256), zeta=np.linspace(0.0, 1.0, 256))
    start = time.perf_counter()
    jax.block_until_ready(jf.stability_map(**axes).abscissa)
    first = time.perf_counter() - start
    start = time.perf_counter()
    smap = jf.stability_map(**axes)
    jax.block_until_ready(smap.abscissa)
    warm = time.perf_counter() - start
    path = smap.save(out / "stability_map_k4_zeta.npz")
    a = np.asarray(smap.abscissa)
    print(f"{a.size} matrices: first call {first:.2f} s (compile + run), warm {warm:.2f} s")
    for f, panel in zip(FREQS_HZ, a):
        print(f"  {f:5.2f} Hz: Hurwitz on {np.mean(panel < 0):6.1%} of the grid")
    print(f"saved {path}")


if __name__ == "__main__":
    main(pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "jaxfish-out/stability"))

"""python-control's stability margins of jaxfish's open loop: the reference of
`tests/test_control.py` and of `benchmarks/margins_check.py` (one implementation)."""

from __future__ import annotations

import control
import numpy as np

import jaxfish as jf

DEFAULT_TUNED_HZ = (0.1, 0.55, 1.05, 2.05)
FIELDS = (
    "gain_margin",
    "phase_crossover_hz",
    "phase_margin_deg",
    "gain_crossover_hz",
    "delay_margin_s",
    "delay_crossover_hz",
)


def control_margins(model, tuned_hz) -> dict:
    """`control.stability_margins` of `jf.to_control(part="open")`, in jaxfish's units (Hz,
    s, degrees), with the delay margin from its list of every gain crossover."""
    sys_open = jf.to_control(model, tuned_hz=tuned_hz, part="open")
    gm, pm, _, wpc, wgc, _ = control.stability_margins(sys_open)
    _, pm_all, _, _, wc_all, _ = control.stability_margins(sys_open, returnall=True)
    if len(wc_all):
        delays = np.deg2rad(np.remainder(pm_all, 360.0)) / wc_all
        i = int(np.argmin(delays))
        dm, wdm = delays[i], wc_all[i]
    else:
        dm, wdm = np.inf, np.nan
    two_pi = 2 * np.pi
    return dict(
        gain_margin=gm,
        phase_crossover_hz=wpc / two_pi,
        phase_margin_deg=pm,
        gain_crossover_hz=wgc / two_pi,
        delay_margin_s=dm,
        delay_crossover_hz=wdm / two_pi,
    )

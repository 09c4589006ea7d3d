"""Matplotlib figures (saved as PNG); matplotlib is imported only when a figure is drawn."""

from __future__ import annotations

import pathlib

import numpy as np


def _pyplot():
    """`matplotlib.pyplot` on the non-interactive Agg canvas (figures go to files)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def identifier_figure(traj, path: pathlib.Path, *, title: str = "") -> pathlib.Path:
    """The paper's Fig. 3A: r1 vs r_hat1, r2 vs r_hat2, omega_hat vs w0 (in Hz)."""
    plt = _pyplot()
    t = np.asarray(traj.ts)
    fig, axes = plt.subplots(3, 1, figsize=(6.4, 6.4), sharex=True)
    for ax, i, label in ((axes[0], 0, "position $r_1$"), (axes[1], 1, "velocity $r_2$")):
        ax.plot(t, np.asarray(traj.r[:, i]), color="tab:red", lw=1.5, label="refuge $r$")
        ax.plot(
            t,
            np.asarray(traj.r_hat[:, i]),
            "--",
            color="tab:green",
            lw=1.5,
            label=r"identified $\hat r$",
        )
        ax.set_ylabel(label)
    axes[0].legend(loc="upper right", fontsize=8)
    f0 = float(traj.omega_ref) / (2 * np.pi)
    axes[2].axhline(f0, color="tab:red", lw=1.5, label=f"$f_0$ = {f0:.3g} Hz")
    axes[2].axhspan(0.98 * f0, 1.02 * f0, color="tab:red", alpha=0.15, label="2% band")
    axes[2].plot(
        t,
        np.asarray(traj.omega_hat) / (2 * np.pi),
        "--",
        color="tab:green",
        lw=1.5,
        label=r"$\hat\omega / 2\pi$",
    )
    tc = float(traj.convergence_time())
    if np.isfinite(tc):
        axes[2].axvline(tc, color="0.4", lw=0.8, ls=":")
        axes[2].text(tc, 0.05 * f0, f" locked at {tc:.2f} s", fontsize=8, color="0.3")
    axes[2].set_ylabel("frequency (Hz)")
    axes[2].set_xlabel("time (s)")
    axes[2].legend(loc="lower right", fontsize=8)
    if title:
        axes[0].set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def bode_figure(curves, points, path: pathlib.Path, *, title: str = "") -> pathlib.Path:
    """Gain and phase against frequency (Hz).

    `curves`: list of `(label, freq_hz, complex response, style dict)` drawn as lines;
    `points`: list of `(label, freq_hz, gain, phase_deg, style dict)` drawn as markers.
    """
    plt = _pyplot()
    fig, (ax_g, ax_p) = plt.subplots(2, 1, figsize=(6.4, 6.0), sharex=True)
    for label, f, h, style in curves:
        h = np.asarray(h)
        ax_g.plot(f, np.abs(h), label=label, **style)
        ax_p.plot(f, np.degrees(np.unwrap(np.angle(h))), label=label, **style)
    for label, f, gain, phase, style in points:
        ax_g.plot(f, gain, ls="none", label=label, **style)
        ax_p.plot(f, phase, ls="none", label=label, **style)
    ax_g.set_xscale("log")
    gains = [np.abs(np.asarray(h)) for _, _, h, _ in curves] + [
        np.asarray(g) for _, _, g, _, _ in points
    ]
    allg = np.concatenate([g.ravel() for g in gains])
    allg = allg[np.isfinite(allg) & (allg > 0)]
    if allg.size and allg.max() / allg.min() > 20:
        ax_g.set_yscale("log")  # keep small gains readable next to runaway ones
    ax_g.set_ylabel("gain")
    ax_p.set_ylabel("phase (deg)")
    ax_p.set_xlabel("frequency (Hz)")
    ax_g.legend(fontsize=8)
    for ax in (ax_g, ax_p):
        ax.grid(True, which="both", alpha=0.3)
    if title:
        ax_g.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def sos_identifier_figure(ts, omegas, gammas, freqs_hz, path: pathlib.Path) -> pathlib.Path:
    """`omega_hat(t)` under a sum of sines, one line per adaptive gain, with the stimulus
    component frequencies as horizontal lines."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for f in np.asarray(freqs_hz):
        ax.axhline(f, color="0.85", lw=0.8, zorder=0)
    for g, w in zip(gammas, omegas):
        ax.plot(np.asarray(ts), np.asarray(w) / (2 * np.pi), lw=1.2, label=f"gamma = {g:g}")
    ax.set_xlabel("time (s)")
    ax.set_ylabel(r"$\hat\omega / 2\pi$ (Hz)")
    ax.set_title("Identifier under the 13-sine refuge (grey: stimulus frequencies)", fontsize=10)
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path

"""What the adaptive identifier does under the 13-sine refuge, as gamma and Am vary.

    python scripts/sum_of_sines_identifier.py [OUT_DIR]

Simulates the identifier (inside the full model) for a grid of adaptive gains gamma and
of Am = s * [[-4, 1], [-4, -4]] (faster state estimation for larger s), and records, over
the last 40 s of 60 s: the distribution of omega_hat, how often theta_hat > 0 (omega_hat
clamped to 0), and which stimulus component omega_hat sits nearest to. Writes two PNGs
and prints a table. Uses the public API only.
"""

import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np

import jaxfish as jf
from jaxfish._plotting import legend_beside, pyplot, save, styled

jf.configure()

GAMMAS = np.array([5.0, 20.0, 50.0, 200.0, 1000.0])
AM_SCALES = np.array([0.25, 1.0, 4.0])
T1, T_START = 60.0, 20.0


def run(gamma, scale, stim):
    ident = jf.AdaptiveIdentifier(scale * jnp.array([[-4.0, 1.0], [-4.0, -4.0]]), jnp.eye(2), gamma)
    ts = jnp.linspace(T_START, T1, 2001)
    traj = jf.simulate(
        jf.TrackingModel(), ident, stim, t1=T1, ts=ts, run=jf.RunSettings(max_steps=400_000)
    )
    return traj.omega_hat / (2 * jnp.pi), traj.theta_hat


def main(out_dir: pathlib.Path) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    stim = jf.limbs_stimulus()  # cm; equal-velocity amplitudes of the LIMBS refuge
    freqs = np.asarray(stim.freqs_hz)
    g, s = np.meshgrid(GAMMAS, AM_SCALES, indexing="ij")
    f_hat, theta = jax.vmap(lambda a, b: run(a, b, stim))(
        jnp.asarray(g.ravel()), jnp.asarray(s.ravel())
    )
    f_hat, theta = np.asarray(f_hat).reshape(g.shape + (-1,)), np.asarray(theta)
    theta = theta.reshape(g.shape + (-1,))
    print(
        f"{'gamma':>7} {'Am x':>5} {'median f_hat':>12} {'IQR (Hz)':>14} {'theta>0':>8} "
        f"{'nearest component (share of time)':>36}"
    )
    for i, gamma in enumerate(GAMMAS):
        for j, scale in enumerate(AM_SCALES):
            fh = f_hat[i, j]
            nearest = freqs[np.argmin(np.abs(fh[:, None] - freqs[None, :]), axis=1)]
            vals, counts = np.unique(nearest[fh > 0], return_counts=True)
            top = vals[np.argmax(counts)] if vals.size else np.nan
            share = counts.max() / fh.size if vals.size else 0.0
            q1, q3 = np.percentile(fh, [25, 75])
            print(
                f"{gamma:7.0f} {scale:5.2f} {np.median(fh):12.3f} {q1:6.3f}-{q3:6.3f} "
                f"{np.mean(theta[i, j] > 0):8.2f} {top:28.2f} ({share:.2f})"
            )
    # Averaged over the stimulus, the update law drives theta_hat towards the least-squares
    # fit of dr2/dt = theta r1: theta* = -sum(A^2 w^2) / sum(A^2).
    amps = np.asarray(stim.amplitudes)
    f_eff = np.sqrt(np.sum(amps**2 * freqs**2) / np.sum(amps**2))
    print(f"averaged prediction sqrt(sum A^2 f^2 / sum A^2) = {f_eff:.3f} Hz")
    _figures(f_hat, freqs, f_eff, out_dir)


@styled
def _figures(f_hat, freqs, f_eff, out_dir):
    plt = pyplot()
    fig, axes = plt.subplots(
        1, len(AM_SCALES), figsize=(11, 3.8), sharey=True, layout="constrained"
    )
    bins = np.linspace(0, 2.2, 111)
    for j, (ax, scale) in enumerate(zip(axes, AM_SCALES)):
        for f in freqs:
            ax.axvline(f, color="0.85", lw=0.8, zorder=0)
        ax.axvline(f_eff, color="k", lw=1, ls="--", zorder=0)
        for i, gamma in enumerate(GAMMAS):
            ax.hist(f_hat[i, j], bins=bins, histtype="step", density=True, label=f"{gamma:g}")
        ax.set_title(f"identifier matrix $A_m$ scaled by {scale:g}")
        ax.set_xlabel(r"frequency estimate $\hat\omega/2\pi$ (Hz)")
    axes[0].set_ylabel("density over t = 20-60 s (1/Hz)")
    legend_beside(axes[-1], title=r"adaptive gain $\gamma$")
    fig.suptitle(
        "Frequency estimate under the 13-sine refuge (grey: its components; dashed: "
        f"the averaged prediction {f_eff:.2f} Hz)",
        fontsize=10,
    )
    save(fig, out_dir / "sos_identifier_histograms.png")
    print(f"wrote {out_dir / 'sos_identifier_histograms.png'}")


if __name__ == "__main__":
    main(pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "jaxfish-out"))

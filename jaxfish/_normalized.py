"""`NormalizedIdentifier`: the normalised law of `jf.AdaptiveIdentifier` under its own name."""

from __future__ import annotations

from ._identifier import AdaptiveIdentifier


def NormalizedIdentifier(  # noqa: N802 (a constructor alias, named as the class it builds)
    Am=((-4.0, 1.0), (-4.0, -4.0)),
    Q=((1.0, 0.0), (0.0, 1.0)),
    gamma=None,
    omega_min=None,
    lambda_m=None,
    floor=None,
) -> AdaptiveIdentifier:
    """`jf.AdaptiveIdentifier(..., normalized=True)`: the paper's identifier with its
    adaptation normalised by a filtered signal power (see there for the law, its
    defaults and what becomes of Propositions 1 and 2).

    **Arguments:** as `jf.AdaptiveIdentifier`, without `normalized`.

    **Returns:**

    An `AdaptiveIdentifier` with `normalized=True`.
    """
    return AdaptiveIdentifier(
        Am, Q, gamma, omega_min, normalized=True, lambda_m=lambda_m, floor=floor
    )

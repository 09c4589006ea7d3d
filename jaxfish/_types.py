"""Array types shared by the annotations."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeAlias

import numpy as np
from jaxtyping import Array, ArrayLike

# A JAX or a numpy array: what the helpers that read `.shape`/`.dtype` of an input accept
# (Python scalars and lists, which `jaxtyping.ArrayLike` also admits, have neither).
AnyArray: TypeAlias = Array | np.ndarray

# What the public entry points accept: anything `jnp.asarray` reads, flat Python lists
# included (`jaxtyping.ArrayLike` leaves sequences out).
ArrayInput: TypeAlias = ArrayLike | Sequence[ArrayLike]

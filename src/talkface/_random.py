"""One way to turn a ``random_state`` argument into a generator (never the global numpy RNG)."""

from __future__ import annotations

import numpy as np

RandomState = None | int | np.random.Generator


def check_random_state(random_state: RandomState) -> np.random.Generator:
    """Return a :class:`numpy.random.Generator` for None, an int seed or a Generator."""
    if isinstance(random_state, np.random.Generator):
        return random_state
    if random_state is None or isinstance(random_state, (int, np.integer)):
        return np.random.default_rng(random_state)
    from talkface.errors import ParameterError

    raise ParameterError(
        f"random_state must be None, an int or a numpy Generator; got {type(random_state).__name__}"
    )

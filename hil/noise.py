"""The emulated drives' measurement noise: one seeded stream of standard normal samples per emulator.

Both emulators (``hil/odrive_emulator.py``, ``hil/dji_emulator.py``) add Gaussian noise to each wheel's motion
feedback, in this order per feedback frame: the angle's (``hil.pos_noise_counts`` > 0), then the speed's
(``hil.vel_noise`` > 0), wheel 0, 1, 2. The samples come from numpy's default generator (PCG64) seeded with
``hil.seed``, drawn in blocks; numpy draws the same sequence whatever the block sizes, so the batched evaluator
(``tools/batch/plant.py``) reproduces the emulators' noise exactly, sample for sample, from the same seed and
:func:`draws_per_feedback`.
"""

from __future__ import annotations

import numpy as np

_BLOCK = 4096


def draws_per_feedback(pos_std: float, vel_std: float) -> int:
    """Samples one wheel's feedback frame takes from the stream (angle noise if on, then speed noise if on)."""
    return int(pos_std > 0.0) + int(vel_std > 0.0)


def generator(seed: int | None) -> np.random.Generator:
    """The noise generator of an emulator seeded with ``seed`` (the batched evaluator makes one per candidate)."""
    return np.random.default_rng(seed)


class NormalStream:
    """Standard normal samples from :func:`generator` (``seed``), one at a time (a block refilled in place).

    Parameters
    ----------
    seed : int or None
        Seed of the generator (None: fresh entropy, not reproducible).
    """

    def __init__(self, seed: int | None) -> None:
        self._rng = generator(seed)
        self._buf = np.empty(_BLOCK)
        self._i = _BLOCK

    def next(self) -> float:
        """The next sample."""
        if self._i == _BLOCK:
            self._rng.standard_normal(out=self._buf)
            self._i = 0
        z = float(self._buf[self._i])
        self._i += 1
        return z

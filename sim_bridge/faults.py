"""Faults the sim injects on its published joint states, seeded (``state_faults``)."""

import numpy as np

STATE_FAULTS = ("duplicate", "reorder", "jump", "late")
REALTIME_STATE_FAULTS = ("late",)  # the others need the lockstep clock; 'late' the wall's
CLOCK_JUMP_NS = 500_000_000  # the 'jump' state fault [ns]
LATE_STEPS = 15  # the 'late' state fault: held back 15 steps (state_timeout < 15 ms < 20 ms)


class StateFaults:
    """Seeded faults on the published joint states (lockstep): at each step, with the
    given probability, one of the kinds; a clock jump happens at most once."""

    def __init__(self, kinds, probability: float, seed: int):
        self.kinds = [k for k in kinds if k in STATE_FAULTS]
        self.probability = float(probability)
        self._rng = np.random.default_rng(seed + 104729)
        self.jumped = False

    def draw(self) -> str | None:
        if not self.kinds or self._rng.random() >= self.probability:
            return None
        kind = self.kinds[int(self._rng.integers(len(self.kinds)))]
        if kind == "jump":
            if self.jumped:
                return None
            self.jumped = True
        return kind

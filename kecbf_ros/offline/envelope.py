"""Series of any length in a fixed number of points, for figures: the min/max envelope.

Time is cut into ``buckets`` equal bins from the first sample; each bin keeps the least
and the greatest value of each column. When a sample falls past the last bin, the bins
double in width (pairs merged), so an hour takes the same memory as a second. Drawn as a
line through each bin's min and max, the envelope looks like the full series at any
resolution up to the bin count (a figure is about 900 pixels wide), and every peak shows:
a spike above K_max is never averaged away.
"""

import numpy as np

BUCKETS = 2048
FIRST_WIDTH_S = 1e-3  # a bin starts as one 1 kHz step
BATCH = 4096  # samples given one at a time, added together


class Envelope:
    """Per-bin min and max of ``columns`` values over time [s]; NaN values are skipped."""

    def __init__(self, columns: int = 1, buckets: int = BUCKETS,
                 width_s: float = FIRST_WIDTH_S):
        self.columns, self.buckets, self.width = columns, buckets, width_s
        self.origin: float | None = None
        self.lo = np.full((buckets, columns), np.inf)
        self.hi = np.full((buckets, columns), -np.inf)
        self.count = np.zeros(buckets, dtype=np.int64)
        self.total = 0
        self._batch_t: list[float] = []
        self._batch_v: list[tuple] = []

    def add_one(self, t: float, *values: float) -> None:
        """One sample, buffered: added with the next ``BATCH`` (a call per sample costs)."""
        self._batch_t.append(t)
        self._batch_v.append(values)
        if len(self._batch_t) >= BATCH:
            self._flush()

    def _flush(self) -> None:
        if self._batch_t:
            t, v = self._batch_t, self._batch_v
            self._batch_t, self._batch_v = [], []
            self.add(np.array(t), np.array(v, dtype=float))

    def add(self, t: np.ndarray, values: np.ndarray) -> None:
        """Samples at times ``t`` [s] ((n,)), ``values`` (n,) or (n, columns)."""
        if self._batch_t and len(t):
            self._flush()  # in order
        t = np.asarray(t, dtype=float)
        if not len(t):
            return
        values = np.asarray(values, dtype=float).reshape(len(t), self.columns)
        if self.origin is None:
            self.origin = float(t[0])
        latest = float(np.max(t))
        while latest - self.origin >= self.buckets * self.width:
            self._widen()
        index = np.clip(((t - self.origin) // self.width).astype(np.int64), 0,
                        self.buckets - 1)
        np.fmin.at(self.lo, index, values)
        np.fmax.at(self.hi, index, values)
        np.add.at(self.count, index, 1)
        self.total += len(t)

    def _widen(self) -> None:
        """Bins twice as wide: each pair merged into the first half."""
        half = self.buckets // 2
        self.lo[:half] = np.fmin(self.lo[0::2], self.lo[1::2])
        self.hi[:half] = np.fmax(self.hi[0::2], self.hi[1::2])
        self.count[:half] = self.count[0::2] + self.count[1::2]
        self.lo[half:], self.hi[half:], self.count[half:] = np.inf, -np.inf, 0
        self.width *= 2.0

    def __len__(self) -> int:
        return self.total + len(self._batch_t)

    def line(self, column: int = 0, shift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(t [s], value) to draw: each filled bin's min then max at its centre, times less
        ``shift``."""
        self._flush()
        filled = np.flatnonzero(self.count > 0)
        lo, hi = self.lo[filled, column], self.hi[filled, column]
        keep = np.isfinite(lo)
        filled, lo, hi = filled[keep], lo[keep], hi[keep]
        centre = (self.origin or 0.0) + (filled + 0.5) * self.width - shift
        return np.repeat(centre, 2), np.column_stack([lo, hi]).ravel()

    def minimum(self, column: int = 0) -> float:
        self._flush()
        values = self.lo[self.count > 0, column]
        return float(values.min()) if len(values) else float("nan")

    def maximum(self, column: int = 0) -> float:
        self._flush()
        values = self.hi[self.count > 0, column]
        return float(values.max()) if len(values) else float("nan")


class Decimated:
    """At most ``points`` samples of a series, evenly spaced in sample count: every
    stride-th, the stride doubling as the series grows (for what is costly to compute per
    sample, such as the end effector's position from q)."""

    def __init__(self, columns: int, points: int = BUCKETS):
        self.points, self.stride, self.seen = points, 1, 0
        self.t = np.zeros(0)
        self.values = np.zeros((0, columns))

    def add(self, t: np.ndarray, values: np.ndarray) -> None:
        index = np.arange(self.seen, self.seen + len(t))
        keep = index % self.stride == 0
        self.t = np.r_[self.t, t[keep]]
        self.values = np.vstack([self.values, values[keep]])
        self.seen += len(t)
        while len(self.t) > self.points:
            kept = np.arange(len(self.t))  # the samples kept are multiples of the stride
            self.t, self.values = self.t[kept % 2 == 0], self.values[kept % 2 == 0]
            self.stride *= 2

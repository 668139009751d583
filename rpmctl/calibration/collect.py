"""Collect encoder readings at the stations of a calibration plan: stop, settle, average.

A loop listener sums the encoder angles during each sampling window (preallocated
arrays: nothing grows in the cycle) and records the averages to the MCAP log.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from ..trajectory import Plan


class Collector:
    """Averages the encoder angles over each sampling window of ``plan``.

    The sums are of differences from the window's first reading, which keeps them small
    and exact; ``readings()`` gives the means, standard deviations and counts.
    """

    def __init__(self, plan: Plan, set_id: int, recorder=None):
        self.plan = plan
        self.set_id = set_id
        self.recorder = recorder
        m = len(plan.windows)
        self.base = np.zeros((m, 3))
        self.sum = np.zeros((m, 3))
        self.sumsq = np.zeros((m, 3))
        self.n = np.zeros(m, dtype=int)
        self._done = np.zeros(m, dtype=bool)
        self.skipped = np.zeros(m, dtype=int)  # an unsampled station's: cycles the loop missed over its window
        self._k = 0
        self._missed = None  # loop.missed at the last cycle seen

    def __call__(self, loop, now, js, est):
        if loop.plan is not self.plan or loop.plan_t0 is None:
            return
        t = now - loop.plan_t0
        wins = self.plan.windows
        k = self._k
        missed = loop.missed
        while k < len(wins) and t >= wins[k].t1:
            if self.n[k] == 0 and self._missed is not None:
                self.skipped[k] = missed - self._missed  # jumped over between the last cycle and this one
            self._finish(k, now)
            k += 1
        self._k = k
        self._missed = missed
        if k < len(wins) and wins[k].t0 <= t:
            q = js.position
            if self.n[k] == 0:
                self.base[k] = q
            b = self.base[k]
            for i in range(3):
                d = q[i] - b[i]
                self.sum[k, i] += d
                self.sumsq[k, i] += d * d
            self.n[k] += 1

    def mean_std(self, k):
        n = max(int(self.n[k]), 1)
        mean = self.sum[k] / n
        var = np.maximum(self.sumsq[k] / n - mean**2, 0.0) * n / max(n - 1, 1)
        return self.base[k] + mean, np.sqrt(var)

    def _finish(self, k, now):
        if self._done[k] or self.n[k] == 0:
            return
        self._done[k] = True
        if self.recorder is not None:
            q, sd = self.mean_std(k)
            w = self.plan.windows[k]
            self.recorder.record("/calibration/sample", now, (self.set_id, k, q[0], q[1], q[2], sd[0], sd[1], sd[2],
                                                              int(self.n[k]), w.target[0], w.target[1]))

    def finish_all(self, now):
        for k in range(len(self.plan.windows)):
            self._finish(k, now)

    @property
    def complete(self) -> bool:
        return bool(np.all(self.n > 0))

    @property
    def unsampled(self) -> list[int]:
        """The stations whose window no cycle of the loop ran in."""
        return [int(k) for k in np.flatnonzero(self.n == 0)]

    @property
    def stalled_over(self) -> list[int]:
        """The unsampled stations the loop jumped over: it missed cycles across the window (in
        real time a stall of the host longer than the window; the loop skips what it missed)."""
        return [int(k) for k in np.flatnonzero((self.n == 0) & (self.skipped > 0))]

    def readings(self):
        """(q, sd, n, targets, index) of the sampled stations, in the plan's order; ``index``
        is each one's station number in the plan (an unsampled station has no row)."""
        index = np.flatnonzero(self.n > 0)
        q = np.zeros((len(index), 3))
        sd = np.zeros((len(index), 3))
        for j, k in enumerate(index):
            q[j], sd[j] = self.mean_std(k)
        targets = np.array([w.target for w in self.plan.windows], float).reshape(-1, 2)[index]
        return q, sd, self.n[index].copy(), targets, index


def write_csv(path: Path, sets: list[tuple]) -> None:
    """Rows of (set, q, sd, n, targets, index) sets (Collector.readings()); ``index``, the
    station's number in its plan, may be left out (then the row's)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["set", "index", "q1_rad", "q2_rad", "q3_rad", "std1_rad", "std2_rad", "std3_rad", "n",
                    "target_x_m", "target_y_m"])
        for set_id, q, sd, n, targets, *rest in sets:
            index = rest[0] if rest else range(len(q))
            for k in range(len(q)):
                w.writerow([set_id, int(index[k]), *(f"{v:.12g}" for v in q[k]), *(f"{v:.6g}" for v in sd[k]),
                            int(n[k]), f"{targets[k][0]:.6f}", f"{targets[k][1]:.6f}"])

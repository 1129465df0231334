"""The reorder window: measurements from the link put in vehicle-clock order before the estimator sees
them. Streams arrive interleaved and a little out of order (a GPS fix is sent after the IMU samples of
its instant); each item waits until the newest IMU sample is ``window_s`` past it. At equal times a
motor report comes first, then the attitude, the IMU sample and the fix (the thrust acts on the sample
of its own instant).

The window is bounded: an item of another stream more than ``MAX_AHEAD_OF_IMU_S`` ahead of the newest
IMU sample (the IMU sets the clock) would never be released in time (a clock that is not the IMU's), and
one older than what its own stream has already released would reach the estimator out of order; both
are refused and counted. Before any IMU
sample (nothing is released then) it holds at most ``MAX_ITEMS``, dropping the oldest."""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable

from companion.model.measurements import (
    AttitudeMeasurement,
    FlightStateReport,
    GpsMeasurement,
    ImuMeasurement,
    MotorMeasurement,
    VelocityMeasurement,
)

_PRIORITY = {MotorMeasurement: 0, AttitudeMeasurement: 1, ImuMeasurement: 2, GpsMeasurement: 3,
             VelocityMeasurement: 4, FlightStateReport: 5}
MAX_AHEAD_OF_IMU_S = 2.0
MAX_ITEMS = 4096  # about 10 s of every stream at the rates the service asks for


class ReorderWindow:
    def __init__(self, window_s: float, reject: Callable[[str], object] = lambda reason: None):
        """``reject(reason)``: counts an item the window refuses or drops."""
        self.window_s = window_s
        self.newest_imu_s = -math.inf  # the vehicle's "now", as far as the service has heard
        self._reject = reject
        self._heap: list = []
        self._seq = 0
        self._released_s: dict[type, float] = {}  # per kind of item, the newest time released

    def push(self, item) -> bool:
        """Hold ``item`` until the window passes it; False (counted) when it is refused."""
        kind = type(item)
        t = item.t_s
        if kind is not ImuMeasurement and t > self.newest_imu_s + MAX_AHEAD_OF_IMU_S and self.newest_imu_s > -math.inf:
            self._reject("ahead_of_imu_clock")
            return False
        if t < self._released_s.get(kind, -math.inf):
            self._reject("late_for_reorder_window")
            return False
        heap = self._heap
        if len(heap) >= MAX_ITEMS:
            heapq.heappop(heap)
            self._reject("reorder_window_full")
        heapq.heappush(heap, (t, _PRIORITY[kind], self._seq, item))
        self._seq += 1
        if kind is ImuMeasurement and t > self.newest_imu_s:
            self.newest_imu_s = t
        return True

    def pop_due(self):
        """The items the window has passed, oldest first."""
        limit = self.newest_imu_s - self.window_s
        heap = self._heap
        released = self._released_s
        while heap and heap[0][0] <= limit + 1e-9:
            item = heapq.heappop(heap)[3]
            released[type(item)] = item.t_s
            yield item

    def clear(self) -> None:
        """Forget everything held (a vehicle reboot: its clock starts again)."""
        self._heap.clear()
        self._released_s.clear()
        self.newest_imu_s = -math.inf

    def __len__(self) -> int:
        return len(self._heap)

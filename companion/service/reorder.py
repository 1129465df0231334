"""The reorder window: measurements from the link put in vehicle-clock order before the estimator sees
them. Streams arrive interleaved and a little out of order (a GPS fix is sent after the IMU samples of
its instant); each item waits until the newest IMU sample is ``window_s`` past it. At equal times a
motor report comes first, then the attitude, the IMU sample and the fix (the thrust acts on the sample
of its own instant)."""

from __future__ import annotations

import heapq
import math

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


class ReorderWindow:
    def __init__(self, window_s: float):
        self.window_s = window_s
        self.newest_imu_s = -math.inf  # the vehicle's "now", as far as the service has heard
        self._heap: list = []
        self._seq = 0

    def push(self, item) -> None:
        heapq.heappush(self._heap, (item.t_s, _PRIORITY[type(item)], self._seq, item))
        self._seq += 1
        if type(item) is ImuMeasurement and item.t_s > self.newest_imu_s:
            self.newest_imu_s = item.t_s

    def pop_due(self):
        """The items the window has passed, oldest first."""
        limit = self.newest_imu_s - self.window_s
        heap = self._heap
        while heap and heap[0][0] <= limit + 1e-9:
            yield heapq.heappop(heap)[3]

    def clear(self) -> None:
        """Forget everything held (a vehicle reboot: its clock starts again)."""
        self._heap.clear()
        self.newest_imu_s = -math.inf

    def __len__(self) -> int:
        return len(self._heap)

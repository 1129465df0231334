"""The production filter's state and its retraction (it belongs to the model, not the filter).

Mean: position and velocity (NED), rotation body FRD -> NED, wind (NED), and optionally the wind's
rate, the world-frame force disturbance Delta1, the accelerometer's offset (body FRD, m/s^2: the bias
an autopilot leaves in, and a specific force fixed to the airframe) and the thrust scale (the true
thrust over the motor model's: battery sag, prop wear). Tangent vector, in this order:

    [dpos (3), dvel (3), dtheta (3), dwind (3), (dwind_rate (3)), (dDelta1 (3)), (dbias (3)), (dscale (1))]

with ``R (+) dtheta = R exp(hat(dtheta))`` (paper-notes item 5) and plain addition elsewhere.
``x.plus(dx).minus(x) == dx`` for |dtheta| < pi (tested). Sigma points are kept flat: one
(N, dof - 3) array of the Euclidean parts and one (N, 3, 3) array of rotations, so every point is
retracted and propagated in one pass.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from companion.model import so3


@dataclass(frozen=True)
class NavLayout:
    """Which optional blocks the state carries, and where each sits in the tangent vector and in the
    flat vector of its Euclidean parts (``NavState.vector()``: the tangent order without the attitude)."""

    wind_rate: bool = True
    force_disturbance: bool = False
    accel_bias: bool = False
    thrust_scale: bool = False

    def blocks(self) -> tuple[tuple[str, int], ...]:
        """(name, size) of every block, in tangent order."""
        out = [("pos", 3), ("vel", 3), ("att", 3), ("wind", 3)]
        if self.wind_rate:
            out.append(("wind_rate", 3))
        if self.force_disturbance:
            out.append(("force_dist", 3))
        if self.accel_bias:
            out.append(("accel_bias", 3))
        if self.thrust_scale:
            out.append(("thrust_scale", 1))
        return tuple(out)

    def tangent_slice(self, name: str) -> slice:
        """Where a block sits in the tangent vector; KeyError for a block not carried."""
        return self._slices[0][name]

    @cached_property
    def _slices(self) -> tuple[dict[str, slice], dict[str, slice]]:
        """Every block's slice in the tangent vector, and every Euclidean block's in NavState.vector()."""
        tangent: dict[str, slice] = {}
        vector: dict[str, slice] = {}
        t = v = 0
        for name, size in self.blocks():
            tangent[name] = slice(t, t + size)
            t += size
            if name != "att":
                vector[name] = slice(v, v + size)
                v += size
        return tangent, vector

    @cached_property
    def dof(self) -> int:
        return sum(size for _, size in self.blocks())

    @property
    def rate_slice(self) -> slice | None:
        return self._slices[0].get("wind_rate")

    @property
    def dist_slice(self) -> slice | None:
        return self._slices[0].get("force_dist")

    def vector_slice(self, name: str) -> slice:
        """Where a Euclidean block sits in ``NavState.vector()``; KeyError for "att" or a block not carried."""
        try:
            return self._slices[1][name]
        except KeyError:
            raise KeyError(f"no Euclidean block {name!r} in {self}") from None

POS, VEL, ATT, WIND = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)


# NavState's attribute of each Euclidean block
_ATTRIBUTE = {"pos": "pos_ned", "vel": "vel_ned", "wind": "wind_ned", "wind_rate": "wind_rate_ned",
              "force_dist": "force_dist_ned", "accel_bias": "accel_bias_body", "thrust_scale": "thrust_scale"}


@dataclass
class NavState:
    """One state of the production filter (see the module docstring). A block the layout does not carry
    keeps its value (zero, or a thrust scale of one) through plus and minus."""

    pos_ned: np.ndarray
    vel_ned: np.ndarray
    rot_body_to_ned: np.ndarray
    wind_ned: np.ndarray
    wind_rate_ned: np.ndarray
    force_dist_ned: np.ndarray
    layout: NavLayout
    accel_bias_body: np.ndarray = field(default_factory=lambda: np.zeros(3))
    thrust_scale: np.ndarray = field(default_factory=lambda: np.ones(1))

    @property
    def dof(self) -> int:
        return self.layout.dof

    def _euclidean(self) -> list[tuple[str, np.ndarray]]:
        return [(name, getattr(self, _ATTRIBUTE[name])) for name, _ in self.layout.blocks() if name != "att"]

    def _with(self, values: dict, rot: np.ndarray) -> NavState:
        parts = {attr: values.get(name, getattr(self, attr)) for name, attr in _ATTRIBUTE.items()}
        return NavState(parts["pos_ned"], parts["vel_ned"], rot, parts["wind_ned"], parts["wind_rate_ned"],
                        parts["force_dist_ned"], self.layout, parts["accel_bias_body"], parts["thrust_scale"])

    def copy(self) -> NavState:
        return self._with({name: v.copy() for name, v in self._euclidean()}, self.rot_body_to_ned.copy())

    def plus(self, dx: np.ndarray) -> NavState:
        sl = self.layout.tangent_slice
        return self._with({name: v + dx[sl(name)] for name, v in self._euclidean()},
                          so3.plus(self.rot_body_to_ned, dx[ATT]))

    def minus(self, other: NavState) -> np.ndarray:
        parts = []
        for name, _ in self.layout.blocks():
            if name == "att":
                parts.append(so3.minus(self.rot_body_to_ned, other.rot_body_to_ned))
            else:
                parts.append(getattr(self, _ATTRIBUTE[name]) - getattr(other, _ATTRIBUTE[name]))
        return np.concatenate(parts)

    # -- flat forms: the filter keeps its mean as vector() and a rotation; the batch forms serve tests and tools
    def vector(self) -> np.ndarray:
        """The Euclidean parts in tangent order without the attitude: [x, v, v_w, (v_w'), (Delta1), ...]."""
        return np.concatenate([v for _, v in self._euclidean()])

    @classmethod
    def from_vector(cls, vec: np.ndarray, rot: np.ndarray, layout: NavLayout, template: NavState) -> NavState:
        values = {name: vec[layout.vector_slice(name)] for name, _ in layout.blocks() if name != "att"}
        out = template._with(values, rot)
        out.layout = layout
        return out

    def plus_batch(self, dx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Retract every row of dx (N, dof): (vector parts (N, dof - 3), rotations (N, 3, 3))."""
        vec = self.vector() + dx[:, vector_index(self.layout)]
        return vec, self.rot_body_to_ned @ so3.exp_batch(dx[:, ATT])

    def minus_batch(self, vec: np.ndarray, rot: np.ndarray) -> np.ndarray:
        """Tangent vectors (N, dof) from this state to each (vector, rotation) pair."""
        out = np.empty((vec.shape[0], self.layout.dof))
        out[:, vector_index(self.layout)] = vec - self.vector()
        out[:, ATT] = so3.minus_batch(rot, self.rot_body_to_ned)
        return out


_VECTOR_INDEX: dict[NavLayout, np.ndarray] = {}


def vector_index(layout: NavLayout) -> np.ndarray:
    """Tangent-vector columns of the Euclidean parts, in the order of NavState.vector() (cached)."""
    idx = _VECTOR_INDEX.get(layout)
    if idx is None:
        idx = _VECTOR_INDEX[layout] = np.concatenate([np.arange(sl.start, sl.stop) for name, sl in
                                                      layout._slices[0].items() if name != "att"])
    return idx


class NavStateSpace:
    """The state as the production filter handles it, and the retraction that belongs to it (as in ukfm,
    the filter never looks inside a state).

    The filter keeps the mean flat: the Euclidean parts as one vector (``NavState.vector()``) and the
    rotation. It works on deviations in the *filter order* ``[dtheta (3), Euclidean parts (dof - 3)]``,
    the attitude first; ``x (+) dx = (vec + dx[3:], R exp(hat(dx[:3])))`` (paper-notes item 5). The filter
    asks this class for its sigma points, for the retraction of a correction, for where a block sits
    (``index``), and for covariances in either order; a new state entry is a new block of NavLayout and
    of the models, with nothing to change in the filter's step.
    """

    def __init__(self, layout: NavLayout):
        self.layout = layout
        self.dof = n = layout.dof
        self.points = 2 * n + 1
        to_filter = np.r_[ATT, vector_index(layout)]  # filter-order entry i is tangent entry to_filter[i]
        self._to_tangent = np.argsort(to_filter)
        self._to_filter_flat = (to_filter[:, None] * n + to_filter[None, :]).ravel()
        self._to_tangent_flat = (self._to_tangent[:, None] * n + self._to_tangent[None, :]).ravel()
        # the sigma points, kept from step to step: deviations [dtheta | the Euclidean parts themselves]
        # (the central point's dtheta stays zero) and rotations
        self._dev = np.zeros((self.points, n))
        self._rot = np.empty((self.points, 3, 3))

    # -- where things are
    def index(self, name: str) -> slice:
        """Filter-order slice of a Euclidean block ("pos", "vel", "wind", ...)."""
        v = self.layout.vector_slice(name)
        return slice(3 + v.start, 3 + v.stop)

    def vector_slice(self, name: str) -> slice:
        """Slice of a Euclidean block in the flat mean vector."""
        return self.layout.vector_slice(name)

    # -- the mean, flat
    @staticmethod
    def flatten(state: NavState) -> tuple[np.ndarray, np.ndarray]:
        return state.vector(), state.rot_body_to_ned

    def unflatten(self, vec: np.ndarray, rot: np.ndarray, template: NavState) -> NavState:
        return NavState.from_vector(vec, rot, self.layout, template)

    # -- orders
    def cov_to_filter(self, P_tangent: np.ndarray) -> np.ndarray:
        n = self.dof
        return np.asarray(P_tangent, float).take(self._to_filter_flat).reshape(n, n)

    def cov_to_tangent(self, P_filter: np.ndarray) -> np.ndarray:
        n = self.dof
        return P_filter.take(self._to_tangent_flat).reshape(n, n)

    def to_tangent(self, dx_filter: np.ndarray) -> np.ndarray:
        """A deviation (or the rows/columns of a matrix, along its last axis) from filter to tangent order."""
        return dx_filter[..., self._to_tangent]

    # -- the retraction
    @staticmethod
    def retract(vec: np.ndarray, rot: np.ndarray, dx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``x (+) dx`` of a flat mean, dx in filter order."""
        return vec + dx[3:], rot @ so3.exp(dx[0:3])

    @staticmethod
    def local(vec: np.ndarray, rot: np.ndarray, vec0: np.ndarray, rot0: np.ndarray) -> np.ndarray:
        """``x (-) x0`` of two flat means, in filter order: ``[log(R0^T R), vec - vec0]``, so that
        ``retract(vec0, rot0, local(vec, rot, vec0, rot0))`` is x again (NavState.minus, reordered)."""
        out = np.empty(vec.shape[0] + 3)
        out[0:3] = so3.minus(rot, rot0)
        np.subtract(vec, vec0, out=out[3:])
        return out

    def sigma_points(self, vec: np.ndarray, rot: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``X_0 = x``, ``X_i = x (+) S_i``, ``X_n+i = x (+) -S_i`` for the columns S_i of S, a scaled lower
        Cholesky factor of the covariance in filter order: (deviations (2n+1, n) [dtheta | Euclidean
        parts], rotations (2n+1, 3, 3)). The arrays are this object's own, overwritten at the next call.

        S is lower triangular with the attitude first, so only its first three columns have attitude
        entries: 2 n - 6 of the 2 n + 1 points keep the mean's rotation, and three exponentials give
        the other six (each point's negative twin is its transpose).
        """
        n = self.dof
        X = self._dev
        X[0, 3:] = vec
        np.add(X[0], S.T, out=X[1 : n + 1])
        np.subtract(X[0], S.T, out=X[n + 1 :])
        off = rot @ so3.exp_few(X[1:4, 0:3], with_inverses=True)
        R = self._rot
        R[:] = rot
        R[1:4] = off[:3]
        R[n + 1 : n + 4] = off[3:]
        return X, R

    @staticmethod
    def rotated_deviations(dev: np.ndarray, E: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Attitude deviations of the points after every rotation is right-multiplied by the same E (the
        gyro input): ``(R E)^T R exp(dtheta) E = exp(E^T dtheta)``, exactly; rows ``dtheta^T E`` into out."""
        return np.matmul(dev[:, 0:3], E, out=out)

"""The geometric controller's law compiled by numba: ``geometric.control_law``'s own code, not a second copy.

Why: a SITL vehicle runs the law once a step, 200 times a simulated second, and in Python its some 40 small
tuple functions cost about 60 us a step, the largest share of the vehicle's time after the plant
(docs/performance.md "The test suite"). Compiled, a call costs the unboxing of its tuples.

How: numba compiles a function together with the functions it calls, which must be compiled too. Each
function of the law is compiled here from its code object with a namespace in which the helpers it calls
are their compiled forms; geometric.py itself stays plain Python (the reference, and what runs where numba
does not). ``tests/test_controller.py`` holds the two equal to the last bit on random states and over a
closed-loop flight.
"""

from __future__ import annotations

import functools
import types
from collections.abc import Callable

from companion.control import geometric

# callees before callers: a function is compiled into a namespace that already holds its helpers' compiled forms
_HELPERS = ("_cross", "_dot", "_add", "_add_2nd", "_sub", "_mat_vec", "_feedback", "_integrate_clamped",
            "_unit_vector_derivatives", "_desired_attitude")


@functools.cache
def compiled_control_law() -> Callable | None:
    """``geometric.control_law`` compiled by numba (its cache beside geometric.py, or numba's own where that is
    not writable), or None where numba does not import (armv7: pyproject installs no numba there). Compiled
    at the first call: a few seconds once, then loaded from the cache."""
    try:
        from numba import njit
    except ImportError:
        return None
    namespace = dict(vars(geometric))

    def compiled(name: str, **options):
        fn = getattr(geometric, name)
        copy = types.FunctionType(fn.__code__, namespace, fn.__name__, fn.__defaults__, fn.__closure__)
        copy.__qualname__ = fn.__qualname__
        return njit(cache=True, **options)(copy)

    for name in _HELPERS:
        namespace[name] = compiled(name, inline="always")
    return compiled("control_law")


def fastest_control_law() -> Callable:
    """The compiled law where numba runs, else the Python one: the same arithmetic either way."""
    return compiled_control_law() or geometric.control_law

"""Experiments and demonstrations: the paper's Monte Carlo runs, closed-loop flights, the benchmark, the
demo and ``simulate``. The only part of companion that may use the bundled SITL (sitl_stub)."""

"""Physics of a multirotor in wind: SO(3), airframe parameters, dynamics, motors, integrators."""

"""The live service (``companion run``): the wiring (``app``), the flight's estimator and its lifecycle
(``flight``), the vehicle-clock reorder window (``reorder``), stream supervision (``supervision``), what
it says on the link (``outputs``), what it writes to the log (``records``), its config, and the process
around them (``run``, ``systemd``)."""

"""companion: live 3D wind estimation for multirotors, as a MAVLink companion-computer service.

One subpackage per part, the arrows between them one way (README, "What is here";
tests/test_architecture.py checks them): ``model`` (the physics) and ``control`` at the bottom;
``estimation`` and ``link`` on the model, knowing nothing of each other; ``logs`` (the MCAP format) on
its own; ``service`` wiring link, estimation and logs; ``analysis`` (replay, review, calibrate) on the
service's processing; ``experiments``, the only part that may use the bundled SITL.
"""

__version__ = "0.1.0"

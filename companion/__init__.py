"""companion: live 3D wind estimation for multirotors, as a MAVLink companion-computer service.

Layout: ``companion.model`` is the physics (SE(3) rigid body, drag, motors); ``companion.control``
the geometric controller. The estimators, the MAVLink layer and the service arrive in their own
subpackages and know nothing of each other's insides.
"""

__version__ = "0.1.0"

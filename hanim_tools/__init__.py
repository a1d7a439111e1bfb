"""hanim-tools: animate H-Anim humanoids from body-worn MARG sensors.

A rebuild of the system of F. Yildiz, "Implementation of a human avatar for
the MARG project in networked virtual environments" (Naval Postgraduate
School, 2004): rebase VRML97 H-Anim humanoids into nested X3D HAnim ones,
turn MARG sensor data into orientations, and stream them to many viewers.
"""

__version__ = "0.1.0"
__all__ = ["__version__"]

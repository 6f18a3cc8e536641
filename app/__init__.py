"""SpReg workstation: autonomous CT-to-patient registration for robotic bronchoscopy.

Layers (dependencies point one way): ``ui`` -> ``workflow`` -> (``pipeline``, ``devices``,
``sessions``). ``pipeline`` is pure computation; ``devices`` wraps hardware and its simulators.
"""

__version__ = "0.1.0"

"""AsterNav: depth from a coded-aperture camera and structured light, for flying in the dark.

Subpackages are imported on demand; importing :mod:`asternav` has no side effects.
"""

__version__ = "0.1.0"

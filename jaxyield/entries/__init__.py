"""The built-in models' registry entries (importing this package registers them): each
module is one model's whole description for generic code (see :class:`jaxyield.Model`)."""

from . import epm, fluidity, sgr  # noqa: F401

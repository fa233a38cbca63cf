"""vfconsole: the operator console for SDF virtual-fixture cooperative robot drilling."""

__version__ = "0.1.0"

"""collect: teleoperation data collection with a virtual-robot preview."""

__version__ = "0.1.0"

"""The driver tests' fixture (the rig itself is in ``driver_rig.py``)."""

from driver_rig import rig_factory

__all__ = ["rig_factory"]

"""mvcap core: the camera and rig geometry, the messages between stages, and the synthetic world.

This package is the bottom layer. Everything else (drivers, calibration, fusion, appliance, web) may import it;
it imports none of them.
"""

__version__ = "0.1.0"

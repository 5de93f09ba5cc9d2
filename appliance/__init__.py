"""The appliance: configuration, the real-time pipeline, recording, services and the `mvcap` command line.

Sits on top of fusion, calibration and drivers; knows nothing of HTTP (that is `web`).
"""

"""Calibration: intrinsics, the stereo pairs, the whole rig (wand or board bundle adjustment), ground plane,
and the quality report. Produces `mvcap.geometry.Rig`s; knows nothing of the appliance or HTTP.
"""

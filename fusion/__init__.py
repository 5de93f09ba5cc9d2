"""Binocular subsystems and the fusion centre (paper §II–III), with pluggable fusion modes.

Inputs and outputs are the plain messages of `mvcap.messages`, so subsystems and the centre can run in
different processes or machines.
"""

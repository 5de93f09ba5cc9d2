"""mvcap's benchmarks: one home for measuring the appliance, outside the runtime package (not in the wheel).

`bench.run` is `mvcap bench` (offline figures in `bench.offline`, the live ones in `bench.live`);
`bench.harness` starts a real `mvcap run` on a port, for the live bench and for the end-to-end tests. The scripts beside them
(`detect_render.py`, `fusion_modes.py`, `calibration_wand.py`, `compare_fusion.sh`) measure one part each and
run from a source checkout. NOT here: anything the appliance needs at run time.
"""

"""Capture: rig control over serial (GRBL 1.1 and a line protocol), a fault-injectable simulated rig
with a virtual camera, capture plans, the session journal and the postprocessing to a BTF.

Pure numpy / pyserial / OpenCV; never imports bpy. pyserial and OpenCV are imported by the
modules that need them, so importing this package is cheap.
"""

"""The simulated electropneumatic rig, its sensor, other sample sources, and the publisher."""

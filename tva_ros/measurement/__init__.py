"""The measured channel: torsional vibration from tooth timing, and the model calibrated to it.

Pure numerics (no rclpy, no message types): ``encoder`` turns one engine cycle of encoder
edge times into order amplitudes and phases at the encoder's station; ``channel`` does it cycle by
cycle for the live node and ``tva analyze`` alike; ``wheel`` is the wheel calibration file (a
wheel's learned tooth-pitch errors); ``comparison`` sets them
beside the model's; ``calibration`` fits model parameters (absolute damping, damper
properties) to measured order amplitudes. The encoder signal itself is simulated by
``tva_ros.sim.encoder``.
"""

"""The measured channel: torsional vibration from tooth timing, and the model calibrated to it.

Pure numerics (no rclpy, no message types): ``encoder`` turns one engine cycle of encoder
edge times into order amplitudes and phases at the encoder's station; ``comparison`` sets them
beside the model's; ``calibration`` fits model parameters (absolute damping, damper
properties) to measured order amplitudes. The encoder signal itself is simulated by
``tva_ros.sim.encoder``.
"""

"""Condition monitoring (no ROS): misfire and imbalance, damper temperature, crankshaft fatigue,
the safe operating envelope and the damper-health verdict. Pure numerics on top of ``core``;
``pipeline.ConditionMonitor`` runs them per solved cycle for the solver node and ``tva analyze``."""

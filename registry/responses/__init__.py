"""Each human driver's learned response to the costs (``planner.response``), kept as the
SP learns it: the model and the evidence of every maneuver behind it."""

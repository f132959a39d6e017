"""Scenarios run on the co-simulation runtime: the closed-loop scenarios and the interaction (rig) experiments."""

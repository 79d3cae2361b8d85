"""Engines over the NumPyro models: particle filter, planner, NUTS, SMC, grid, closed loop."""

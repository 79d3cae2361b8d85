"""probgrasp: probabilistic sensor-based grasping (CLI, scenarios, run directories)."""

__version__ = "0.1.0"

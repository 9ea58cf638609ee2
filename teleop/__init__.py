"""The teleoperation loop: master, operator, smoothing, control, feedback, metrics, CLI."""

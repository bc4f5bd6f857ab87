"""The pipeline off the robot: evaluation against ground truth, replay, profiling, the demo."""

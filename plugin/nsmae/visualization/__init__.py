"""Pictures a person would rather look at than read: learning curves, renders, boxes on images."""

from nsmae.visualization.curves import LearningCurveHook, plot_learning_curves, read_log_json

__all__ = ["LearningCurveHook", "plot_learning_curves", "read_log_json"]

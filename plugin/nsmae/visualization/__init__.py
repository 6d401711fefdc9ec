"""Pictures a person would rather look at than read: learning curves, renders, boxes on images."""

from nsmae.visualization.curves import LearningCurveHook, plot_learning_curves, read_log_json
from nsmae.visualization.render import (
    collect_render,
    load_pretrainer,
    load_sample_batch,
    pick_rays,
    plot_rays,
    plot_render_bev,
    plot_render_cameras,
    save_figure,
    visualize_render,
)

__all__ = [
    "LearningCurveHook", "plot_learning_curves", "read_log_json",
    "collect_render", "load_pretrainer", "load_sample_batch", "pick_rays", "plot_rays", "plot_render_bev",
    "plot_render_cameras", "save_figure", "visualize_render",
]

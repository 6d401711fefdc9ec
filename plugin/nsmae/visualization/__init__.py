"""Pictures a person would rather look at than read: learning curves, renders, boxes on images.

Everything here draws what it is given (logs, render records, batches and predictions) into a
``matplotlib.figure.Figure``, without pyplot and without switching the matplotlib backend; building models
and loading checkpoints is :mod:`nsmae.apis`.
"""

from nsmae.visualization.curves import converged, plot_learning_curves, read_log_json
from nsmae.visualization.render import pick_rays, plot_rays, plot_render_bev, plot_render_cameras, save_figure

__all__ = [
    "converged", "plot_learning_curves", "read_log_json",
    "pick_rays", "plot_rays", "plot_render_bev", "plot_render_cameras", "save_figure",
]

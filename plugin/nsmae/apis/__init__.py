"""What tools and notebooks call: build a config's parts with its geometry and classes, load a trained model.

The runner builds with the same functions, so a model built here is the model a run trains.
"""

from nsmae.apis.builders import build_dataset, build_metrics, build_model, check_classes, config_context
from nsmae.apis.inference import (
    collect_render,
    load_config,
    load_model,
    load_pretrainer,
    load_sample_batch,
    render_to_mcap,
    visualize_render,
)
from nsmae.apis.metadata import compare_inputs, input_metadata

__all__ = ["config_context", "build_model", "build_dataset", "build_metrics", "check_classes", "input_metadata",
           "compare_inputs"]
__all__ += ["load_config", "load_model", "load_pretrainer", "load_sample_batch", "collect_render", "visualize_render",
            "render_to_mcap"]

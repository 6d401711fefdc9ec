"""Converters from public datasets and robot logs to the nsmae info format (``docs/dataset_format.md``).

Each converter module is imported on its own (``nsmae.datasets.converters.nuscenes``,
``nsmae.datasets.converters.kitti``); the ``data_tools/convert_*.py`` scripts are their command lines.
"""

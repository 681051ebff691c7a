"""Desktop viewer (Open3D GUI): results folders (`view_results`) and running estimators (`LiveViewer`).

The window runs in its own process (`python -m r2live_ti.apps.viewer`); this package's import is
light (no Open3D until a window opens). See launch.py for the process model, events.py for the
bounded queue between the estimator and the window, model.py for what is shown.
"""
from .display import NO_DISPLAY_MESSAGE, NoDisplayError, display_available, require_display
from .events import EventQueue, ImageProcessed
from .launch import LiveViewer, ViewerError, pipeline_accepts_subscribers, view_results

__all__ = ["view_results", "LiveViewer", "ImageProcessed", "EventQueue", "NoDisplayError", "ViewerError",
           "require_display", "display_available", "pipeline_accepts_subscribers", "NO_DISPLAY_MESSAGE"]

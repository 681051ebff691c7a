"""Data sources: one protocol (`base.Source`), an explicit registry, chosen from the path."""
from .base import DamageReport, Source, open_source, register, registered

_LOADED = False


def _load_builtin_sources() -> None:
    """Register the built-in sources once, in probe order (explicit, no entry-point magic)."""
    global _LOADED
    if _LOADED:
        return
    _LOADED = True
    import importlib

    for mod in ("mcap_source", "rosbag_source", "euroc_source"):
        try:
            importlib.import_module(f"{__name__}.{mod}").register_source()
        except ModuleNotFoundError as exc:  # a source module not written yet in this checkout
            if exc.name != f"{__name__}.{mod}":
                raise


__all__ = ["DamageReport", "Source", "open_source", "register", "registered"]

"""Data sources: one protocol (`base.Source`), an explicit registry, chosen from the path."""
from .base import DamageReport, Source, open_source, register, registered

_LOADED = False


def _load_builtin_sources() -> None:
    """Register the built-in sources once, in probe order (explicit, no entry-point magic)."""
    global _LOADED
    if _LOADED:
        return
    _LOADED = True
    from . import euroc_source, mcap_source, rosbag_source  # noqa: PLC0415 - registered on first use

    for mod in (mcap_source, rosbag_source, euroc_source):
        mod.register_source()


__all__ = ["DamageReport", "Source", "open_source", "register", "registered"]

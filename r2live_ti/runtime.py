"""Taichi runtime initialisation. The only place in the library that calls `ti.init`.

Apps and test fixtures call `init(arch)` once; importing any module never initialises Taichi.
"""
from __future__ import annotations

import contextlib
import io
import logging
import os
import threading

from .errors import RuntimeBackendError

log = logging.getLogger(__name__)

ARCHES = ("cpu", "cuda", "vulkan", "metal", "auto")
_lock = threading.Lock()
_state: dict = {"arch": None}


def _ti_arch(ti, name: str):
    # "auto" asks Taichi for a GPU; Taichi itself falls back to the CPU when none is usable.
    return {"auto": ti.gpu, "cpu": ti.cpu, "cuda": ti.cuda, "vulkan": ti.vulkan,
            "metal": ti.metal}[name]


def _arch_family(name: str) -> str:
    """Taichi reports CPU backends by ISA (x64, arm64); we call them all "cpu"."""
    return "cpu" if name in ("x64", "arm64", "x86_64", "cpu") else name


def init(arch: str = "cpu", *, debug: bool = False, kernel_profiler: bool = False,
         cpu_max_num_threads: int | None = None, random_seed: int = 0) -> str:
    """Initialise Taichi once per process and return the backend name actually in use.

    Calling again with the same arch is a no-op; a different arch re-initialises Taichi (all
    fields are lost, so owners must be rebuilt). Raises RuntimeBackendError when the backend
    requested explicitly is not available.
    """
    if arch not in ARCHES:
        raise RuntimeBackendError(f"unknown Taichi arch {arch!r}; choose one of {', '.join(ARCHES)}")
    with _lock:
        if _state["arch"] is not None and _state.get("requested") == (arch, kernel_profiler):
            return _state["arch"]
        os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")  # keep stdout clean for --json
        import taichi as ti  # noqa: PLC0415 - Taichi is imported lazily on purpose

        kwargs = dict(arch=_ti_arch(ti, arch), debug=debug, kernel_profiler=kernel_profiler,
                      offline_cache=True, random_seed=random_seed, log_level=ti.WARN)
        if cpu_max_num_threads:
            kwargs["cpu_max_num_threads"] = int(cpu_max_num_threads)
        with contextlib.redirect_stdout(io.StringIO()) as banner:  # ti.init prints "Starting on arch"
            ti.init(**kwargs)
        log.debug(banner.getvalue().strip())
        used = _arch_family(str(ti.lang.impl.current_cfg().arch).split(".")[-1])
        if arch not in ("auto", used):
            raise RuntimeBackendError(
                f"Taichi backend {arch!r} is not available here (fell back to {used!r}); "
                "use --arch cpu or install the driver")
        _state.update(arch=used, requested=(arch, kernel_profiler))
        log.info("taichi initialised on %s", used)
        return used


def current_arch() -> str | None:
    """The backend in use, or None before `init`."""
    return _state["arch"]


def describe_default_backend(arch: str = "cpu") -> str:
    """Which backend `init(arch)` would use, without initialising Taichi."""
    if arch != "auto":
        return arch
    try:
        from taichi._lib import core  # noqa: PLC0415 - compiled-in backends, no device probe
    except Exception:  # noqa: BLE001
        return "cpu"
    built = [n for n in ("cuda", "vulkan", "metal") if getattr(core, f"with_{n}")()]
    return f"auto (first usable of {', '.join(built + ['cpu'])})"


def sync() -> None:
    """Wait for queued kernels (stage timings are taken only after a sync)."""
    if _state["arch"] is not None:
        import taichi as ti  # noqa: PLC0415
        ti.sync()


def kernel_profile_records() -> list[tuple[str, float]]:
    """Per-launch (kernel name, milliseconds) recorded since `init(kernel_profiler=True)`.

    Empty when the profiler is off. Syncs first, so every launched kernel is counted.
    """
    if _state["arch"] is None or not _state.get("requested", (None, False))[1]:
        return []
    import taichi as ti  # noqa: PLC0415

    prog = ti.lang.impl.get_runtime().prog
    prog.sync_kernel_profiler()
    prog.update_kernel_profiler()
    return [(str(r.name), float(r.kernel_time)) for r in prog.get_kernel_profiler_records()]


def clear_kernel_profile() -> None:
    """Forget the profiler records collected so far (e.g. after warm-up)."""
    if _state["arch"] is not None and _state.get("requested", (None, False))[1]:
        import taichi as ti  # noqa: PLC0415

        ti.profiler.clear_kernel_profiler_info()

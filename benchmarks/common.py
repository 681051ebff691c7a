"""Shared helpers for the pipeline / peer / consistency benchmarks (issue 7).

- `cached_recording(...)`: simulate a recording once and keep it under a cache folder outside the
  repository (default ~/.cache/r2live_ti/bench, override with R2LIVE_BENCH_CACHE). The cache key
  holds the simulator arguments and the last git commit of r2live_ti/sim, so a committed simulator
  change re-simulates.
- `stats_ms(values)`: median / p95 / p99 / mean / max of a sample in milliseconds.
- `markdown_table(headers, rows)`: a GitHub markdown table.
- `machine()`: CPU model, cores, load average, memory, Python / Taichi / NumPy versions.
- `run_child(script, args)`: run a benchmark step in a fresh Python process (so peak RSS and Taichi
  compile caches are per run) and return the JSON it writes.
- `write_doc_section(path, name, text)`: replace (or append) one marked section of docs/benchmarks.md.

Benchmarks only: nothing here is imported by the library.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CACHE = Path(os.environ.get("R2LIVE_BENCH_CACHE", Path.home() / ".cache" / "r2live_ti" / "bench"))


# ---------------------------------------------------------------------------------------------
# recordings
# ---------------------------------------------------------------------------------------------

def _sim_hash() -> str:
    """Cache key of the simulator: the last git commit touching r2live_ti/sim (uncommitted edits in
    flight do not invalidate the cache; delete the cache folder to force a re-simulation), or a hash
    of r2live_ti/sim/*.py outside a git checkout. R2LIVE_BENCH_SIM_KEY pins the key (reuse one set of
    recordings across benchmarks while the simulator is being committed to)."""
    if os.environ.get("R2LIVE_BENCH_SIM_KEY"):
        return os.environ["R2LIVE_BENCH_SIM_KEY"]
    import r2live_ti.sim as sim  # noqa: PLC0415

    sim_dir = Path(sim.__file__).parent
    try:
        out = subprocess.run(["git", "log", "-1", "--format=%H", "--", "."], cwd=sim_dir, capture_output=True,
                             text=True, timeout=10)
        if out.returncode == 0 and out.stdout.strip():
            return "git-" + out.stdout.strip()[:10]
    except (OSError, subprocess.SubprocessError):
        pass
    h = hashlib.sha1()
    for p in sorted(sim_dir.glob("*.py")):
        h.update(p.read_bytes())
    return h.hexdigest()[:10]


def cached_recording(scenario: str, *, seed: int = 0, duration_s: float | None = None, lidar: str = "avia",
                     camera: bool = False, faults: str = "", compressed_images: bool = False) -> tuple[Path, dict]:
    """Path of a simulated MCAP (simulated on first use, in a child process) and its summary."""
    dur = "full" if duration_s is None else f"{duration_s:g}s"
    tag = f"{scenario}_{lidar}_{dur}_s{seed}_{'cam' if camera else 'nocam'}{'_jpg' if compressed_images else ''}"
    if faults:
        tag += "_f" + hashlib.sha1(faults.encode()).hexdigest()[:8]
    folder = CACHE / _sim_hash()
    path, meta = folder / f"{tag}.mcap", folder / f"{tag}.json"
    if path.exists() and meta.exists():
        return path, json.loads(meta.read_text())
    folder.mkdir(parents=True, exist_ok=True)
    kw = dict(seed=seed, duration_s=duration_s, lidar=lidar, camera=camera, faults=faults,
              compressed_images=compressed_images)
    code = ("import json,sys\nfrom r2live_ti import runtime\nruntime.init('cpu')\n"
            "from r2live_ti.sim import simulate\n"
            f"s = simulate({scenario!r}, {str(path) + '.tmp'!r}, **json.loads({json.dumps(kw)!r}))\n"
            "s.pop('calibration', None)\n"
            f"open({str(meta) + '.tmp'!r}, 'w').write(json.dumps(s, default=str))\n")
    t0 = time.perf_counter()
    print(f"[bench] simulating {tag} ...", file=sys.stderr, flush=True)
    subprocess.run([sys.executable, "-c", code], check=True)
    os.replace(str(path) + ".tmp", path)
    os.replace(str(meta) + ".tmp", meta)
    print(f"[bench] simulated {tag} in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    return path, json.loads(meta.read_text())


def recording_calibration(path: Path) -> dict:
    """The calibration dict of a recording (through the library's source)."""
    from r2live_ti.io.sources import open_source  # noqa: PLC0415

    src = open_source(path, roles=("imu", "lidar"))
    try:
        return src.calibration()
    finally:
        src.close()


# ---------------------------------------------------------------------------------------------
# statistics and tables
# ---------------------------------------------------------------------------------------------

def stats_ms(values) -> dict:
    """median / p95 / p99 / mean / max / n of a sample already in milliseconds (NaNs dropped)."""
    v = np.asarray([x for x in values if x is not None], float)
    v = v[np.isfinite(v)]
    if not v.size:
        return {"median": None, "p95": None, "p99": None, "mean": None, "max": None, "n": 0}
    return {"median": float(np.median(v)), "p95": float(np.percentile(v, 95)), "p99": float(np.percentile(v, 99)),
            "mean": float(v.mean()), "max": float(v.max()), "n": int(v.size)}


def fmt(x, digits: int = 2) -> str:
    if x is None:
        return "—"
    if isinstance(x, str):
        return x
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if not np.isfinite(x):
        return "nan"
    return f"{x:.{digits}f}"


def markdown_table(headers: list[str], rows: list[list]) -> str:
    out = ["| " + " | ".join(headers) + " |", "|" + "|".join("---" for _ in headers) + "|"]
    out += ["| " + " | ".join(fmt(c) if not isinstance(c, str) else c for c in r) + " |" for r in rows]
    return "\n".join(out)


# ---------------------------------------------------------------------------------------------
# machine and processes
# ---------------------------------------------------------------------------------------------

def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _git_head() -> str:
    """Short HEAD of the repository, '+dirty' when the working tree has uncommitted changes."""
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True,
                              timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                               capture_output=True, text=True, timeout=10).stdout.strip()
        return (head or "?") + ("+dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "?"


def _version(v) -> str:
    return ".".join(map(str, v)) if isinstance(v, tuple) else str(v)


def machine() -> dict:
    import taichi  # noqa: PLC0415

    mem_gb = None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal"):
                mem_gb = int(line.split()[1]) / 1e6
    except OSError:
        pass
    return {"cpu": _cpu_model(), "cores": os.cpu_count(), "load_avg": os.getloadavg(), "mem_gb": mem_gb,
            "python": platform.python_version(), "taichi": _version(taichi.__version__), "numpy": np.__version__,
            "platform": platform.platform(), "sim_key": _sim_hash(), "code": _git_head(), "date_utc": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def machine_line(m: dict | None = None) -> str:
    m = m or machine()
    la = ", ".join(f"{x:.2f}" for x in m["load_avg"])
    return (f"{m['cpu']}, {m['cores']} cores, {m['mem_gb']:.0f} GB RAM, load average {la} (1/5/15 min) "
            f"at start; Python {m['python']}, Taichi {m['taichi']} (arch cpu), NumPy {m['numpy']}; {m['date_utc']}; "
            f"code {m.get('code', '?')}, recordings from simulator {m.get('sim_key', '?')}")


def peak_rss_mb() -> float:
    """Peak resident set size of this process (ru_maxrss, KiB on Linux) in MB."""
    import resource  # noqa: PLC0415

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_child(script: Path, args: list[str], timeout_s: float | None = None) -> dict:
    """Run `script --child-out FILE args...` in a fresh interpreter; return the JSON it wrote."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "child.json"
        subprocess.run([sys.executable, str(script), "--child-out", str(out), *args], check=True,
                       timeout=timeout_s)
        return json.loads(out.read_text())


def write_child(path: str, obj) -> None:
    Path(path).write_text(json.dumps(obj, default=_json_default))


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    return str(o)


# ---------------------------------------------------------------------------------------------
# docs/benchmarks.md sections
# ---------------------------------------------------------------------------------------------

def write_doc_section(path: Path, name: str, text: str) -> None:
    """Replace the block between <!-- bench:NAME --> and <!-- /bench:NAME --> (append if absent)."""
    path = Path(path)
    begin, end = f"<!-- bench:{name} -->", f"<!-- /bench:{name} -->"
    doc = path.read_text() if path.exists() else "# Benchmarks\n"
    block = f"{begin}\n{text.rstrip()}\n{end}"
    if begin in doc and end in doc:
        pre, rest = doc.split(begin, 1)
        post = rest.split(end, 1)[1]
        doc = pre + block + post
    else:
        doc = doc.rstrip() + "\n\n" + block + "\n"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(doc)
    os.replace(tmp, path)


__all__ = ["CACHE", "REPO", "cached_recording", "recording_calibration", "stats_ms", "fmt", "markdown_table",
           "machine", "machine_line", "peak_rss_mb", "run_child", "write_child", "write_doc_section"]

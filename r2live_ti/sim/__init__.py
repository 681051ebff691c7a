"""Deterministic LiDAR + IMU + camera simulator with ground truth (MCAP output).

`simulate(scenario, out_path, ...)` (module `r2live_ti.sim.recording`) writes a recording;
`SCENARIOS` names the built-in scenarios (demo, building, tunnel, aggressive). Importing this
package does not import Taichi; the ray caster is loaded when a simulation runs.
"""
from .faults import FaultSpec, parse_faults
from .recording import simulate
from .scenarios import SCENARIOS, Scenario, SensorRig

__all__ = ["simulate", "SCENARIOS", "Scenario", "SensorRig", "FaultSpec", "parse_faults"]

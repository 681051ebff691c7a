"""The compound manifold SO(3) x R^n of R2LIVE Section IV-A, with right-perturbation boxplus.

    (R, a) [+] (dr, da) = (R Exp(dr), a + da)
    (R1, a1) [-] (R2, a2) = (Log(R2^T R1), a1 - a2)

so that (x [+] d) [-] x == d and x2 [+] (x1 [-] x2) == x1 (DESIGN.md section 3).

`ManifoldLayout` generalises this to a list of named components, each either an SO(3) block
(stored as a 3x3 matrix, 3 error-state dimensions) or a vector block (R^n). It maps names to
slices of the flat error vector, applies boxplus/boxminus component-wise and gives the Jacobian
d((x [+] d) [-] x_ref)/dd at d = 0 (the R2LIVE supplementary "script H" of Section B, blocks
J_r^-1(Log(R_ref^T R)) on SO(3) components and identities elsewhere). The R2LIVE filter state
`[dr_GI, dp_GI, dr_IC, dp_IC, dv_G, db_g, db_a]` (21) is `R2LIVE_LAYOUT`.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from .so3 import exp_so3, jr_inv, log_so3

__all__ = ["boxplus", "boxminus", "boxplus_so3", "boxminus_so3", "Component", "ManifoldLayout",
           "R2LIVE_LAYOUT"]


def boxplus_so3(R, dr) -> np.ndarray:
    """R [+] dr = R Exp(dr) (right perturbation)."""
    return np.asarray(R, np.float64) @ exp_so3(dr)


def boxminus_so3(R1, R2) -> np.ndarray:
    """R1 [-] R2 = Log(R2^T R1), so that R2 [+] (R1 [-] R2) == R1."""
    return log_so3(np.swapaxes(np.asarray(R2, np.float64), -1, -2) @ np.asarray(R1, np.float64))


def boxplus(R, a, dr, da) -> tuple[np.ndarray, np.ndarray]:
    """(R, a) [+] (dr, da) = (R Exp(dr), a + da) on SO(3) x R^n."""
    return boxplus_so3(R, dr), np.asarray(a, np.float64) + np.asarray(da, np.float64)


def boxminus(R1, a1, R2, a2) -> tuple[np.ndarray, np.ndarray]:
    """(R1, a1) [-] (R2, a2) = (Log(R2^T R1), a1 - a2)."""
    return boxminus_so3(R1, R2), np.asarray(a1, np.float64) - np.asarray(a2, np.float64)


@dataclass(frozen=True)
class Component:
    """One block of a compound state: `kind` is "so3" (3x3 matrix, 3 dims) or "vec" (R^dim)."""

    name: str
    kind: str
    dim: int


def _component(spec) -> Component:
    """Accept Component, (name, "so3"|"rot"), (name, n), (name, "vec", n)."""
    if isinstance(spec, Component):
        return spec
    if len(spec) == 2 and spec[1] in ("so3", "rot"):
        return Component(str(spec[0]), "so3", 3)
    if len(spec) == 2 and isinstance(spec[1], (int, np.integer)):
        return Component(str(spec[0]), "vec", int(spec[1]))
    if len(spec) == 3 and spec[1] in ("vec", "so3", "rot"):
        kind = "so3" if spec[1] in ("so3", "rot") else "vec"
        if kind == "so3" and int(spec[2]) != 3:
            raise ValueError(f"SO(3) component {spec[0]!r} must have dim 3")
        return Component(str(spec[0]), kind, int(spec[2]))
    raise ValueError(f"bad component spec {spec!r}: use (name, 'so3'), (name, n) or (name, 'vec', n)")


class ManifoldLayout:
    """Named blocks of a flat error vector; states are dicts name -> value (3x3 or (n,))."""

    def __init__(self, components: Sequence):
        self.components: tuple[Component, ...] = tuple(_component(c) for c in components)
        names = [c.name for c in self.components]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate component names in {names}")
        self.slices: dict[str, slice] = {}
        i = 0
        for c in self.components:
            if c.dim <= 0:
                raise ValueError(f"component {c.name!r} has non-positive dim {c.dim}")
            self.slices[c.name] = slice(i, i + c.dim)
            i += c.dim
        self.dim = i

    def __repr__(self) -> str:
        body = ", ".join(f"{c.name}:{c.kind}{c.dim}" for c in self.components)
        return f"ManifoldLayout({body}; dim={self.dim})"

    def index(self, name: str) -> slice:
        """Slice of the flat error vector that belongs to component `name`."""
        try:
            return self.slices[name]
        except KeyError:
            raise KeyError(f"no component {name!r}; have {list(self.slices)}") from None

    @property
    def so3_names(self) -> list[str]:
        return [c.name for c in self.components if c.kind == "so3"]

    def identity(self) -> dict[str, np.ndarray]:
        """Identity rotations and zero vectors."""
        return {c.name: (np.eye(3) if c.kind == "so3" else np.zeros(c.dim)) for c in self.components}

    def _check_delta(self, d) -> np.ndarray:
        d = np.asarray(d, np.float64)
        if d.shape != (self.dim,):
            raise ValueError(f"error vector must have shape ({self.dim},), got {d.shape}")
        return d

    def boxplus(self, x: Mapping[str, np.ndarray], d) -> dict[str, np.ndarray]:
        """x [+] d component-wise; returns a new dict (keys not in the layout are copied)."""
        d = self._check_delta(d)
        out = dict(x)
        for c in self.components:
            dc = d[self.slices[c.name]]
            out[c.name] = boxplus_so3(x[c.name], dc) if c.kind == "so3" else np.asarray(x[c.name], np.float64) + dc
        return out

    def boxminus(self, x1: Mapping[str, np.ndarray], x2: Mapping[str, np.ndarray]) -> np.ndarray:
        """x1 [-] x2 as a flat (dim,) vector."""
        d = np.empty(self.dim)
        for c in self.components:
            s = self.slices[c.name]
            if c.kind == "so3":
                d[s] = boxminus_so3(x1[c.name], x2[c.name])
            else:
                d[s] = np.asarray(x1[c.name], np.float64) - np.asarray(x2[c.name], np.float64)
        return d

    def boxminus_jacobian(self, x: Mapping[str, np.ndarray], x_ref: Mapping[str, np.ndarray]) -> np.ndarray:
        """d((x [+] d) [-] x_ref)/dd at d = 0: block-diagonal, J_r^-1(Log(R_ref^T R)) on SO(3) blocks.

        This is the R2LIVE supplementary matrix "script H" (Section B, A and B blocks, eq. (23)).
        """
        H = np.eye(self.dim)
        for c in self.components:
            if c.kind == "so3":
                s = self.slices[c.name]
                H[s, s] = jr_inv(boxminus_so3(x[c.name], x_ref[c.name]))
        return H


# The R2LIVE ESIKF error state in the paper's order (21 dims): [dr_GI, dp_GI, dr_IC, dp_IC, dv_G, db_g, db_a].
R2LIVE_LAYOUT = ManifoldLayout([("R_GI", "so3"), ("p_GI", 3), ("R_IC", "so3"), ("p_IC", 3),
                                ("v_G", 3), ("b_g", 3), ("b_a", 3)])

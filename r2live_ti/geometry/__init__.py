"""Geometry in NumPy float64: SO(3), SO(3) x R^n manifolds, SE_2(3) and numerical Jacobians."""
from .manifold import (R2LIVE_LAYOUT, Component, ManifoldLayout, boxminus, boxminus_so3, boxplus,
                       boxplus_so3)
from .numdiff import numerical_jacobian, numerical_jacobian_manifold
from .se23 import (DRI_PAPER_PERM, se23_adjoint, se23_compose, se23_exp, se23_hat, se23_identity,
                   se23_inverse, se23_log, se23_make, se23_split, se23_vee)
from .so3 import (exp_so3, is_rotation, jl, jl_inv, jr, jr_inv, log_so3, normalize_rotation,
                  quat_conjugate_xyzw, quat_multiply_xyzw, quat_wxyz_to_rot, quat_wxyz_to_xyzw,
                  quat_xyzw_to_rot, quat_xyzw_to_wxyz, rot_to_quat_wxyz, rot_to_quat_xyzw,
                  rotation_angle, skew, vee)

__all__ = [
    "skew", "vee", "exp_so3", "log_so3", "jr", "jr_inv", "jl", "jl_inv", "normalize_rotation",
    "is_rotation", "rotation_angle", "quat_xyzw_to_rot", "rot_to_quat_xyzw", "quat_wxyz_to_rot",
    "rot_to_quat_wxyz", "quat_xyzw_to_wxyz", "quat_wxyz_to_xyzw", "quat_multiply_xyzw",
    "quat_conjugate_xyzw",
    "boxplus", "boxminus", "boxplus_so3", "boxminus_so3", "Component", "ManifoldLayout", "R2LIVE_LAYOUT",
    "se23_make", "se23_split", "se23_hat", "se23_vee", "se23_exp", "se23_log", "se23_inverse",
    "se23_compose", "se23_adjoint", "se23_identity", "DRI_PAPER_PERM",
    "numerical_jacobian", "numerical_jacobian_manifold",
]

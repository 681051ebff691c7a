"""Package layout: `kernels/` and `apps/` live at the top of the repository and install as
`r2live_ti.kernels` and `r2live_ti.apps` (DESIGN.md section 2). Everything else is in pyproject.toml."""
from setuptools import find_packages, setup

_ROOTS = {"r2live_ti": "r2live_ti", "r2live_ti.kernels": "kernels", "r2live_ti.apps": "apps"}


def _packages():
    names = []
    for pkg, folder in _ROOTS.items():
        names.append(pkg)
        names.extend(f"{pkg}.{sub}" for sub in find_packages(folder))
    return sorted(set(names))


setup(packages=_packages(), package_dir=dict(_ROOTS), include_package_data=True,
      package_data={"r2live_ti": ["io/schemas/*.msg", "config/*.yaml"]})

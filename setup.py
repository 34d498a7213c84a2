"""Maps the top-level `shared/` and `services/` folders under the `tripilot` namespace.

Everything else lives in pyproject.toml; this file only lists the packages, which
pyproject.toml cannot do for a remapped folder without naming each one by hand.
"""

from setuptools import find_packages, setup

PACKAGES = ["tripilot.shared", "tripilot.services"]
for _top in ("shared", "services"):
    PACKAGES += [f"tripilot.{_top}.{p}" for p in find_packages(_top)]

setup(packages=PACKAGES)

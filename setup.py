"""Package discovery only; all metadata lives in pyproject.toml.

`runtime/` and `training/` map to `vias.runtime` and `vias.training` (see package-dir there). The
sub-packages are found here so that adding a folder with an ``__init__.py`` needs no edit elsewhere.
"""

from setuptools import find_packages, setup

ROOTS = {"vias.runtime": "runtime", "vias.training": "training"}

packages = []
for dotted, folder in ROOTS.items():
    packages.append(dotted)
    packages += [f"{dotted}.{sub}" for sub in find_packages(folder)]

setup(packages=packages)

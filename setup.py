"""The package list, the one packaging detail pyproject.toml cannot state.

The shipped data stay where users and the docs know them, at the repository's root
(profiles/, kpi/, agents/), and travel inside the package as testbed/_data/<name>/,
so that a non-editable ``pip install .`` works from any directory. A package mapped
from another folder has to be named in the package list, which pyproject.toml's
package search cannot extend; everything else is in pyproject.toml.

The one C extension, the UDP relay's compiled release thread (testbed/net/fast/_release.c), is
optional: where it cannot be built (no C compiler or Python headers) the install goes on and the
relays use their pure-Python release path, which each run records (testbed/net/fast).
"""

from setuptools import Extension, find_packages, setup

DATA = ("profiles", "kpi", "agents")

setup(
    packages=find_packages(include=["testbed", "testbed.*"]) + [f"testbed._data.{name}" for name in DATA],
    package_dir={f"testbed._data.{name}": name for name in DATA},
    ext_modules=[Extension("testbed.net.fast._release", ["testbed/net/fast/_release.c"],
                           extra_compile_args=["-O2"], optional=True)],
)

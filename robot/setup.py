"""The robot distribution's one build rule (metadata and dependencies are in pyproject.toml).

``service`` is the server's package too, so listing it would ship every module beside its
``__init__`` (the engine, the settings, the transports); the robot needs only the package itself
(its ``__init__``) and the subpackages its pyproject.toml names. This ``build_py`` keeps just that.
"""

from __future__ import annotations

from typing import Any

from setuptools import setup
from setuptools.command.build_py import build_py

#: The modules of the top-level ``service`` package a robot gets: the package's own __init__.
ROBOT_TOP_LEVEL = {"__init__"}


class RobotBuildPy(build_py):
    """build_py without the server's modules of the top-level ``service`` package."""

    def find_package_modules(self, package: str, package_dir: str) -> list[tuple[str, str, str]]:
        modules: list[Any] = super().find_package_modules(package, package_dir)
        if package == "service":
            return [m for m in modules if m[1] in ROBOT_TOP_LEVEL]
        return modules


setup(cmdclass={"build_py": RobotBuildPy})

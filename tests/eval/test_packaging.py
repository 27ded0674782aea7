"""pyproject.toml: what a plain install ships, and dependency ranges that hold the tested versions."""
import subprocess
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.specifiers import SpecifierSet

ROOT = Path(__file__).resolve().parents[2]

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def _pins() -> dict[str, str]:
    lines = (ROOT / "scripts" / "constraints.txt").read_text().splitlines()
    return dict(line.split("==") for line in lines if line and not line.startswith("#"))


def test_the_package_list_holds_every_package_and_the_data_every_shipped_file():
    """pyproject.toml lists its packages (the resource packages cannot be found by folder), so a
    new subpackage must be added there; and the package-data globs must cover the shipped files."""
    from setuptools import find_packages

    setuptools = PYPROJECT["tool"]["setuptools"]
    code = sorted(find_packages(str(ROOT), include=["vmn*", "forecasting*", "sim*", "eval*"]))
    resources = {name: ROOT / folder for name, folder in setuptools["package-dir"].items()}
    assert sorted(setuptools["packages"]) == sorted(code + list(resources))
    tracked = subprocess.run(["git", "ls-files", "configs", "checkpoints"], cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout.split()
    covered = {str((folder / match).relative_to(ROOT)) for name, folder in resources.items()
               for pattern in setuptools["package-data"][name] for match in
               (str(p.relative_to(folder)) for p in folder.glob(pattern))}
    assert tracked and set(tracked) <= covered


@pytest.mark.parametrize("extra", [None, *PYPROJECT["project"]["optional-dependencies"]])
def test_the_tested_versions_meet_every_declared_range(extra):
    """scripts/setup.sh installs the versions of constraints.txt: each must lie in the range that
    pyproject.toml declares for it, or a user's `pip install vmnbench` gets an untested one."""
    project = PYPROJECT["project"]
    requirements = project["dependencies"] if extra is None else project["optional-dependencies"][extra]
    pins = _pins()
    for requirement in map(Requirement, requirements):
        if requirement.name in pins:
            assert requirement.specifier.contains(pins[requirement.name]), (requirement, pins[requirement.name])


def test_highway_env_is_bounded_to_the_tested_minor_version():
    # sim/highway_env_roads.py overrides highway-env internals (Road.step): a new minor release may change them.
    # The lower bound is the tested release itself, since no older one is tested.
    (highway,) = [Requirement(r) for r in PYPROJECT["project"]["dependencies"] if r.startswith("highway-env")]
    tested = _pins()["highway-env"]
    major, minor, _ = tested.split(".")
    assert highway.specifier == SpecifierSet(f">={tested},<{major}.{int(minor) + 1}")


def test_no_extra_needs_the_nuscenes_devkit():
    # nuscenes-devkit 1.2.0 pins numpy < 2 (the suite's is 2.4.6): scripts/setup.sh installs it
    # with --no-deps instead, and no extra can promise it.
    extras = PYPROJECT["project"]["optional-dependencies"]
    assert not any(Requirement(r).name == "nuscenes-devkit" for rs in extras.values() for r in rs)

"""The installed dependencies lie in the ranges `pyproject.toml` declares, and so do the pins of
`constraints.txt`.

A range states the versions the test suite was run with (README, quick start); a version outside
it is untested, and this test says which. Read from `pyproject.toml` itself: the core
dependencies and the ``dev`` extra (the test suite needs it)."""
from __future__ import annotations

import pathlib
import tomllib
from importlib import metadata

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

ROOT = pathlib.Path(__file__).resolve().parent.parent
PROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def extra_requirements(extra: str) -> list[Requirement]:
    """The requirements of an extra, its self-references (``dmps-jax[brax,sb3]``) expanded."""
    out = []
    for line in PROJECT["optional-dependencies"][extra]:
        req = Requirement(line)
        if canonicalize_name(req.name) == canonicalize_name(PROJECT["name"]):
            for sub in sorted(req.extras):
                out += extra_requirements(sub)
        else:
            out.append(req)
    return out


REQUIREMENTS = [Requirement(r) for r in PROJECT["dependencies"]] + extra_requirements("dev")


def out_of_range(req: Requirement, version: str | None) -> str | None:
    """Why ``version`` (None: not installed) does not satisfy ``req``; None when it does, or when
    ``req``'s environment marker excludes this interpreter."""
    if req.marker is not None and not req.marker.evaluate():
        return None
    if version is None:
        return f"{req.name} is not installed (pyproject.toml: {req})"
    if not req.specifier.contains(version, prereleases=True):
        return f"{req.name} {version} lies outside pyproject.toml's {req}"
    return None


def installed(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


def pins() -> dict[str, str]:
    """constraints.txt's ``name==version`` lines, by canonical name."""
    out = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            name, _, version = line.partition("==")
            assert version, f"constraints.txt: not a name==version pin: {line!r}"
            out[canonicalize_name(name)] = version.strip()
    return out


@pytest.mark.parametrize("req", REQUIREMENTS, ids=str)
def test_installed_version_is_in_the_declared_range(req):
    problem = out_of_range(req, installed(req.name))
    assert problem is None, f"installed: {problem}"


@pytest.mark.parametrize("req", REQUIREMENTS, ids=str)
def test_constraints_pin_is_in_the_declared_range(req):
    pinned = pins()
    assert canonicalize_name(req.name) in pinned, f"constraints.txt does not pin {req.name}"
    problem = out_of_range(req, pinned[canonicalize_name(req.name)])
    assert problem is None, f"constraints.txt: {problem}"


def test_core_install_has_no_torch():
    """torch and SB3 come with the ``sb3`` extra (which ``dev`` includes), never with the core
    package; ``dev`` includes every adapter's extra."""
    core = {canonicalize_name(Requirement(r).name) for r in PROJECT["dependencies"]}
    assert not core & {"torch", "stable-baselines3", "brax", "tensorboardx"}
    sb3 = {canonicalize_name(r.name) for r in extra_requirements("sb3")}
    assert {"torch", "stable-baselines3"} <= sb3
    dev = {canonicalize_name(r.name) for r in extra_requirements("dev")}
    assert {"torch", "stable-baselines3", "brax", "tensorboardx", "pytest"} <= dev


def test_the_check_can_fail():
    """Not vacuous: a range that excludes the installed version, a missing package and a
    version below a lower bound are reported; a matching local build (torch's +cpu) is not."""
    numpy = installed("numpy")
    assert out_of_range(Requirement(f"numpy>{numpy}"), numpy) is not None
    assert out_of_range(Requirement("numpy<1"), numpy) is not None
    assert out_of_range(Requirement("surely-not-installed>=1"), None) is not None
    assert out_of_range(Requirement("jax>=0.10.0,<0.11"), "0.9.2") is not None
    assert out_of_range(Requirement("jax>=0.10.0,<0.11"), "0.11.0") is not None
    assert out_of_range(Requirement("torch==2.13.0"), "2.13.0+cpu") is None
    assert out_of_range(Requirement('numpy<1; python_version < "3"'), numpy) is None

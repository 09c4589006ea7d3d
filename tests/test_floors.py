"""The dependency floors: pyproject's lower bounds and the pins `.ci/run` proves them with.

`.ci/run` installs `scripts/floors.txt` (a pip constraints file) into a fresh venv and runs
`scripts/floors_smoke.py` there; that proves pyproject's floors only while the two files
name the same versions, which this test holds them to.
"""

import pathlib
import sys

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name
from packaging.version import Version

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    tomllib = pytest.importorskip("tomli")

ROOT = pathlib.Path(__file__).resolve().parents[1]


def pyproject_floors(text: str) -> dict[str, Version]:
    """Each runtime dependency's `>=` lower bound (exactly one per dependency)."""
    floors = {}
    for line in tomllib.loads(text)["project"]["dependencies"]:
        req = Requirement(line)
        lower = [s for s in req.specifier if s.operator == ">="]
        assert len(lower) == 1, f"{line!r}: a dependency needs exactly one '>=' floor"
        name = canonicalize_name(req.name)
        assert name not in floors, f"{req.name} is listed twice in pyproject's dependencies"
        floors[name] = Version(lower[0].version)
    return floors


def constraint_pins(text: str) -> dict[str, Version]:
    """Each `name==version` line of a constraints file (comments and blanks skipped)."""
    pins = {}
    for raw in text.splitlines():
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        req = Requirement(line)
        spec = list(req.specifier)
        assert len(spec) == 1 and spec[0].operator == "==", f"{line!r}: pin with '==' only"
        name = canonicalize_name(req.name)
        assert name not in pins, f"{req.name} is pinned twice"
        pins[name] = Version(spec[0].version)
    return pins


def test_floors_file_pins_exactly_pyproject_lower_bounds():
    floors = pyproject_floors((ROOT / "pyproject.toml").read_text())
    pins = constraint_pins((ROOT / "scripts" / "floors.txt").read_text())
    assert {"jax", "jaxlib", "diffrax", "equinox"} <= floors.keys()
    assert pins == floors


def test_a_drifted_floor_is_caught():
    pyproject = '[project]\ndependencies = ["jax>=0.6.1", "numpy>=1.26"]\n'
    assert constraint_pins("jax==0.6.1\nnumpy==1.26.0  # comment\n") == pyproject_floors(pyproject)
    assert constraint_pins("jax==0.6.2\nnumpy==1.26\n") != pyproject_floors(pyproject)
    assert constraint_pins("jax==0.6.1\n") != pyproject_floors(pyproject)
    with pytest.raises(AssertionError, match="exactly one"):
        pyproject_floors('[project]\ndependencies = ["jax"]\n')
    with pytest.raises(AssertionError, match="pin with"):
        constraint_pins("jax>=0.6.1\n")


def test_pre_commit_runs_the_ci_style_and_type_checks():
    """`.pre-commit-config.yaml`'s hooks are the commands `.ci/run` checks with."""
    import yaml

    root = pathlib.Path(__file__).resolve().parent.parent
    config = yaml.safe_load((root / ".pre-commit-config.yaml").read_text())
    entries = [h["entry"] for repo in config["repos"] for h in repo["hooks"]]
    ci = (root / ".ci" / "run").read_text().splitlines()
    for command in ("ruff format --check", "ruff check", "pyright"):
        assert command in entries, command
        assert any(line.strip().startswith(command) for line in ci), command

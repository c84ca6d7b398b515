"""Fixtures of the package's tests: the `formation` binary they compare
with (FORMATION_BIN, as tests/integration/python.rs sets it) and the
repository's scenarios."""

import os
import pathlib
import shutil
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[3]
PAPER = ROOT / "scenarios" / "paper-example2.toml"


@pytest.fixture(scope="session")
def formation_bin():
    exe = os.environ.get("FORMATION_BIN") or shutil.which("formation")
    if not exe:
        pytest.skip("no formation binary: set FORMATION_BIN (tests/integration/python.rs does)")
    return exe


@pytest.fixture(scope="session")
def cli(formation_bin):
    """Runs `formation ARGS`, raising with its output when it fails."""

    def run(*args, check=True, timeout=300):
        p = subprocess.run([formation_bin, *map(str, args)], capture_output=True, text=True, timeout=timeout)
        if check and p.returncode != 0:
            raise AssertionError(f"formation {' '.join(map(str, args))}: exit {p.returncode}\n{p.stdout}\n{p.stderr}")
        return p

    return run


@pytest.fixture
def paper():
    return PAPER

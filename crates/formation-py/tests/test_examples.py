"""The examples run: each starts a live run and puts its law in one agent."""

import os
import pathlib
import subprocess
import sys

EXAMPLES = pathlib.Path(__file__).resolve().parents[1] / "examples"


def run_example(name, formation_bin, *args):
    env = dict(os.environ, FORMATION_BIN=formation_bin)
    p = subprocess.run([sys.executable, str(EXAMPLES / name), *args], capture_output=True, text=True, env=env,
                       timeout=300)
    assert p.returncode == 0, f"{name}: exit {p.returncode}\n{p.stdout}\n{p.stderr}"
    return p.stdout


def test_add_term_changes_the_control_and_keeps_the_formation(formation_bin):
    out = run_example("add_term.py", formation_bin, "--horizon", "1")
    assert "agent 2 with -0.5(v - v_r): final ADE" in out
    change = float(out.rsplit("largest change of u2_x:", 1)[1])
    assert change > 0, out


def test_replace_law_holds_the_hexagon(formation_bin):
    out = run_example("replace_law.py", formation_bin, "--horizon", "5")
    ade = float(out.split("final ADE ")[1].split(",")[0])
    assert ade < 0.05, out

"""Shared by the examples: a live lockstep run of real `formation plant`,
`leader` and agent processes on loopback, with one agent left for Python.

`live_run(scenario, agent_id, control, horizon)` starts the plant (writing
into a temporary directory), the leader and every other agent, runs
`formation.run_agent` for `agent_id` with `control`, and returns the run
read back (`formation.read`)."""

import argparse
import os
import shutil
import socket
import subprocess
import tempfile
import uuid

import formation


def arguments(description, scenario):
    here = os.path.dirname(os.path.abspath(__file__))
    root = os.path.abspath(os.path.join(here, "..", "..", ".."))
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--scenario", default=os.path.join(root, "scenarios", scenario))
    p.add_argument("--horizon", type=float, default=None, help="seconds (default: the scenario's)")
    p.add_argument("--id", type=int, default=2, help="the agent Python runs")
    p.add_argument("--formation", default=os.environ.get("FORMATION_BIN") or shutil.which("formation")
                   or os.path.join(root, "target", "release", "formation"), help="the formation binary")
    return p.parse_args()


def free_endpoint():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def live_run(exe, scenario, agent_id, control, horizon=None):
    agents = formation.check(scenario)["agents"]
    run, endpoint = f"example-{uuid.uuid4().hex[:8]}", free_endpoint()
    out = tempfile.mkdtemp(prefix="formation-example-")
    plant = [exe, "plant", scenario, "--out", out, "--endpoint", endpoint, "--run", run]
    if horizon is not None:
        plant += ["--horizon", str(horizon)]
    quiet = dict(os.environ, RUST_LOG="warn")
    procs = [subprocess.Popen(plant, env=quiet)]
    procs.append(subprocess.Popen([exe, "leader", "--run", run, "--endpoint", endpoint], env=quiet))
    for i in range(1, agents + 1):
        if i != agent_id:
            cmd = [exe, "agent", "--id", str(i), "--run", run, "--endpoint", endpoint]
            procs.append(subprocess.Popen(cmd, env=quiet))
    try:
        formation.run_agent(run, agent_id, endpoint, control=control)
        if procs[0].wait(timeout=600) != 0:
            raise SystemExit("the plant failed")
        return formation.read(out)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()

"""formation.run_agent in a live lockstep run of real `formation plant`,
`leader` and `agent` processes over Zenoh on loopback."""

import os
import socket
import subprocess
import time
import uuid

import numpy as np
import pytest

import formation


def free_endpoint():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


class Processes:
    """`formation` children, killed when the test ends however it ends."""

    def __init__(self, exe, cwd):
        self.exe, self.cwd, self.procs = exe, cwd, []

    def start(self, *args):
        env = dict(os.environ, RUST_LOG="info,zenoh=warn")
        log = open(os.path.join(self.cwd, f"{args[0]}-{len(self.procs)}.log"), "w+")
        p = subprocess.Popen([self.exe, *map(str, args)], cwd=self.cwd, env=env, stdout=log, stderr=subprocess.STDOUT)
        self.procs.append((p, log))
        return p, log

    def wait(self, p, timeout):
        try:
            return p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{p.args} still running after {timeout} s:\n{self.output(p)}")

    def output(self, p):
        log = next(log for q, log in self.procs if q is p)
        log.flush()
        log.seek(0)
        return log.read()

    def wait_for(self, p, text, timeout=30):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if text in self.output(p):
                return
            if p.poll() is not None:
                break
            time.sleep(0.05)
        raise AssertionError(f"{p.args}: no {text!r}:\n{self.output(p)}")

    def close(self):
        for p, log in self.procs:
            if p.poll() is None:
                p.kill()
                p.wait()
            log.close()


@pytest.fixture
def procs(formation_bin, tmp_path):
    ps = Processes(formation_bin, str(tmp_path))
    yield ps
    ps.close()


def start_run(procs, paper, out, horizon, skip):
    """Plant, leader and every agent but `skip`; returns (run id, endpoint, plant)."""
    run, endpoint = f"py-{uuid.uuid4().hex[:12]}", free_endpoint()
    plant, _ = procs.start("plant", paper, "--out", out, "--horizon", horizon, "--endpoint", endpoint, "--run", run)
    procs.start("leader", "--run", run, "--endpoint", endpoint)
    for i in (1, 2, 3, 4):
        if i != skip:
            procs.start("agent", "--id", i, "--run", run, "--endpoint", endpoint)
    return run, endpoint, plant


def test_identity_control_gives_the_sim_bytes(paper, cli, procs, tmp_path):
    out = tmp_path / "live"
    run, endpoint, plant = start_run(procs, paper, out, "0.3", skip=2)
    seen = []

    def identity(inputs, u):
        seen.append((inputs["step"], inputs["agent"], len(inputs["neighbors"])))
        assert inputs["p"].shape == (2,) and u.dtype == np.float64
        return u

    drops = formation.run_agent(run, 2, endpoint, control=identity)
    assert procs.wait(plant, 60) == 0, procs.output(plant)
    assert drops["total"] == 0
    # One call per step 0..=K, in order, with agent 2's two neighbours (1 and 3).
    assert [s for s, _, _ in seen] == list(range(301)) and {(a, n) for _, a, n in seen} == {(2, 2)}
    cli("sim", paper, "--horizon", "0.3", "--out", tmp_path / "sim", "--no-plot")
    assert (out / "timeseries.csv").read_bytes() == (tmp_path / "sim" / "timeseries.csv").read_bytes()


def test_without_control_it_is_formation_agent(paper, cli, procs, tmp_path):
    out = tmp_path / "live"
    run, endpoint, plant = start_run(procs, paper, out, "0.2", skip=4)
    formation.run_agent(run, 4, endpoint)
    assert procs.wait(plant, 60) == 0, procs.output(plant)
    cli("sim", paper, "--horizon", "0.2", "--out", tmp_path / "sim", "--no-plot")
    assert (out / "timeseries.csv").read_bytes() == (tmp_path / "sim" / "timeseries.csv").read_bytes()


def test_a_changed_control_is_what_the_plant_applies(paper, procs, tmp_path):
    out = tmp_path / "live"
    run, endpoint, plant = start_run(procs, paper, out, "0.1", skip=3)
    formation.run_agent(run, 3, endpoint, control=lambda inputs, u: u + np.array([1.0, -2.0]))
    assert procs.wait(plant, 60) == 0, procs.output(plant)
    live = formation.read(str(out)).timeseries
    law = formation.sim(paper, horizon=0.1).timeseries
    # Agent 3's recorded control is the law's plus the term at step 0 (same inputs there).
    assert live["u3_x"][0] == law["u3_x"][0] + 1.0 and live["u3_y"][0] == law["u3_y"][0] - 2.0
    assert not np.array_equal(live["p3_x"], law["p3_x"]), "the plant did not apply the changed control"


def test_a_run_that_does_not_exist_fails_with_the_agents_reason(cli):
    endpoint = free_endpoint()
    with pytest.raises(formation.FormationError, match="no sign of plant after 1s") as e:
        formation.run_agent("no-such-run", 1, endpoint, startup_timeout=1)
    p = cli("agent", "--id", "1", "--run", "no-such-run", "--endpoint", endpoint, "--startup-timeout", "1",
            check=False)
    assert p.returncode == 1 and str(e.value) in p.stderr


def test_a_running_id_and_a_missing_id_are_refused_by_the_plant(paper, procs, tmp_path):
    run, endpoint, plant = start_run(procs, paper, tmp_path / "live", "4", skip=0)
    procs.wait_for(plant, "everyone is here")
    t0 = time.monotonic()
    with pytest.raises(formation.FormationError, match="agent 3 is already running in this run"):
        formation.run_agent(run, 3, endpoint, startup_timeout=5)
    assert time.monotonic() - t0 < 5, "refused at once, not on a timeout"
    with pytest.raises(formation.FormationError, match="the run has no agent 9"):
        formation.run_agent(run, 9, endpoint, startup_timeout=5)
    with pytest.raises(formation.FormationError, match="agent_id 0: agent ids are 1-based"):
        formation.run_agent(run, 0, endpoint)
    # The run goes on unaffected.
    assert procs.wait(plant, 120) == 0, procs.output(plant)


def test_an_exception_in_control_stops_the_agent_and_is_the_cause(paper, procs, tmp_path):
    run, endpoint, plant = start_run(procs, paper, tmp_path / "live", "1", skip=1)

    def failing(inputs, u):
        if inputs["step"] == 5:
            raise ZeroDivisionError("my law broke")
        return u

    with pytest.raises(formation.FormationError, match=r"agent 1: step 5: control raised ZeroDivisionError: my law broke") as e:
        formation.run_agent(run, 1, endpoint, control=failing, step_timeout=5)
    assert isinstance(e.value.__cause__, ZeroDivisionError)
    # The plant sees agent 1 leave and fails the run.
    assert procs.wait(plant, 60) != 0

    run, endpoint, plant = start_run(procs, paper, tmp_path / "live2", "1", skip=1)
    with pytest.raises(formation.FormationError, match="control returned 3 values; agent 1 is 2-D"):
        formation.run_agent(run, 1, endpoint, control=lambda inputs, u: [0.0, 0.0, 0.0])
    assert procs.wait(plant, 60) != 0

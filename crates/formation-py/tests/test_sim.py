"""formation.sim / check / sweep / read against the CLI's own files."""

import csv
import threading

import numpy as np
import pytest

import formation


def read_csv(path):
    """timeseries.csv parsed by Python alone: header order, float64 columns."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    return {name: np.array([float(r[k]) for r in body]) for k, name in enumerate(header)}


def assert_same_columns(got, want):
    assert list(got) == list(want), "columns differ or are in another order"
    for name in want:
        assert got[name].dtype == np.float64
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)


def test_sim_returns_exactly_the_cli_timeseries(paper, cli, tmp_path):
    cli("sim", paper, "--horizon", "0.3", "--out", tmp_path / "cli", "--no-plot")
    run = formation.sim(paper, horizon=0.3)
    want = read_csv(tmp_path / "cli" / "timeseries.csv")
    assert len(want["t"]) == 301
    assert_same_columns(run.timeseries, want)
    assert run.dir is None and run.failure is None
    # The summary is summary.json's: the same metrics as the CLI's run.
    import json

    cli_summary = json.loads((tmp_path / "cli" / "summary.json").read_text())
    assert run.summary["metrics"] == cli_summary["metrics"]
    assert run.summary["scenario"] == "paper-example2" and run.summary["performance"]["engine"] == "sim"


def test_sim_out_writes_the_cli_bytes(paper, cli, tmp_path):
    cli("sim", paper, "--horizon", "0.2", "--out", tmp_path / "cli", "--no-plot")
    run = formation.sim(str(paper), horizon=0.2, out=str(tmp_path / "py"))
    assert run.dir == str(tmp_path / "py")
    assert (tmp_path / "py" / "timeseries.csv").read_bytes() == (tmp_path / "cli" / "timeseries.csv").read_bytes()


def test_overrides_are_the_cli_set(paper, cli, tmp_path):
    cli("sim", paper, "--horizon", "0.2", "--set", "controller.k_c=100", "--set", "agents.1.delay=0.1",
        "--out", tmp_path / "cli", "--no-plot")
    as_dict = formation.sim(paper, horizon=0.2, overrides={"controller.k_c": 100, "agents.1.delay": 0.1})
    as_list = formation.sim(paper, horizon=0.2, overrides=["controller.k_c=100", "agents.1.delay=0.1"])
    want = read_csv(tmp_path / "cli" / "timeseries.csv")
    assert_same_columns(as_dict.timeseries, want)
    assert_same_columns(as_list.timeseries, want)
    plain = formation.sim(paper, horizon=0.2)
    assert not np.array_equal(plain.timeseries["u1_x"], want["u1_x"]), "the override changed nothing"


def test_toml_text_runs_like_its_file(paper):
    from_text = formation.sim(paper.read_text(), horizon=0.1)
    from_file = formation.sim(paper, horizon=0.1)
    assert_same_columns(from_text.timeseries, from_file.timeseries)


def test_errors_raise_with_the_projects_message(paper, tmp_path):
    with pytest.raises(formation.FormationError, match=r"controller\.k_c: must be positive, got -1"):
        formation.sim(paper, overrides={"controller.k_c": -1})
    with pytest.raises(formation.FormationError, match=r"no-such\.toml: cannot read scenario"):
        formation.sim(tmp_path / "no-such.toml")
    with pytest.raises(formation.FormationError, match=r"horizon -1: must be a positive number of seconds"):
        formation.sim(paper, horizon=-1)
    with pytest.raises(formation.FormationError, match=r"controller\.no_such_key"):
        formation.check(paper, overrides={"controller.no_such_key": 1})
    bad = tmp_path / "bad.toml"
    bad.write_text(paper.read_text().replace("k_c = ", "k_c = -", 1))
    with pytest.raises(formation.FormationError, match=r"bad\.toml: controller\.k_c: must be positive"):
        formation.check(bad)
    with pytest.raises(formation.FormationError, match=r"<toml>"):
        formation.check("name = 'x'\n[time]\ncontrol_period = 0\n")
    # Errors are exceptions, not crashes: the interpreter goes on.
    assert formation.check(paper)["agents"] == 4


def test_check_says_what_the_cli_says(paper, cli):
    c = formation.check(paper)
    assert (c["name"], c["run"], c["agents"], c["dim"], c["steps"]) == ("paper-example2", "paper-example2", 4, 2, 10000)
    assert c["edges"] == [(1, 2), (2, 3), (3, 4), (4, 1), (1, 3)]
    assert c["control_period"] == 0.001 and c["horizon"] == 10.0 and c["warnings"] == []
    out = cli("check", paper).stdout
    assert "4 agents in 2-D, 5 edges, 10000 steps" in out
    assert formation.check(paper, horizon=0.5, overrides={"controller.k_c": 100})["steps"] == 500


def test_long_calls_release_the_gil(paper):
    """While sim runs on a thread, this thread keeps running Python."""
    ticks = 0
    worker = threading.Thread(target=formation.sim, args=(paper,), kwargs={"horizon": 10.0})
    worker.start()
    while worker.is_alive():
        ticks += 1
    worker.join()
    # Holding the GIL for the whole run would leave this loop a handful of turns.
    assert ticks > 10_000, f"only {ticks} turns of Python ran beside sim"


def test_a_recording_reads_back_as_the_run(paper, cli, tmp_path):
    mcap = tmp_path / "run.mcap"
    cli("sim", paper, "--horizon", "0.2", "--out", tmp_path / "cli", "--record", mcap, "--no-plot")
    run = formation.read(mcap)
    want = read_csv(tmp_path / "cli" / "timeseries.csv")
    assert_same_columns(run.timeseries, want)
    assert run.summary["scenario"] == "paper-example2"
    kept = formation.read(str(mcap), out=str(tmp_path / "rebuilt"))
    assert (tmp_path / "rebuilt" / "timeseries.csv").read_bytes() == (tmp_path / "cli" / "timeseries.csv").read_bytes()
    assert kept.dir == str(tmp_path / "rebuilt")
    # sim(record=...) writes the same recording.
    formation.sim(paper, horizon=0.2, record=str(tmp_path / "py.mcap"))
    assert_same_columns(formation.read(tmp_path / "py.mcap").timeseries, want)
    # A run directory reads as it is.
    assert_same_columns(formation.read(tmp_path / "cli").timeseries, want)
    with pytest.raises(formation.FormationError, match="not-mcap"):
        (tmp_path / "not-mcap.mcap").write_bytes(b"not an mcap file")
        formation.read(tmp_path / "not-mcap.mcap")


def test_sweep_is_the_cli_sweep(paper, cli, tmp_path):
    cli("sweep", paper, "--runs", "3", "--seed", "7", "--horizon", "0.2", "--threads", "1", "--out", tmp_path / "cli")
    s = formation.sweep(paper, runs=3, seed=7, horizon=0.2, threads=1, out=str(tmp_path / "py"))
    assert s.runs == 3 and 0 <= s.successes <= 3
    assert (tmp_path / "py" / "sweep.csv").read_bytes() == (tmp_path / "cli" / "sweep.csv").read_bytes()
    assert list(s.rows)[0] == "run" and list(s.rows["run"]) == [0.0, 1.0, 2.0]
    with pytest.raises(formation.FormationError, match="runs"):
        formation.sweep(paper, runs=0)


def test_to_pandas_needs_pandas_only_when_called(paper):
    run = formation.sim(paper, horizon=0.01)
    try:
        import pandas  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError):
            run.to_pandas()
    else:
        df = run.to_pandas()
        assert list(df.columns) == list(run.timeseries)

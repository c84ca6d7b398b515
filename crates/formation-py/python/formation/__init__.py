"""Neuro-adaptive formation control (Aryankia & Selmic 2020) from Python.

The functions call the project's Rust libraries (the same code as the
`formation` command) with the GIL released:

- ``sim(scenario, horizon=None, overrides=None)``: an in-process run, as
  ``formation sim``; returns a :class:`Run`.
- ``check(scenario, ...)``: validation, as ``formation check``.
- ``sweep(scenario, runs, ...)``: the seeded robustness sweep, as
  ``formation sweep --runs``.
- ``read(path)``: a run directory, or a ``--record`` MCAP file, as a :class:`Run`.
- ``run_agent(run, agent_id, endpoint=None, control=None)``: take part in a
  live lockstep run as agent ``agent_id``, optionally with your own control law.

Errors raise :class:`FormationError` with the project's message (the file,
the field and what is wrong). See docs/python.md.
"""

from __future__ import annotations

import csv
import json
import math
import os
import tempfile
from typing import Any, Callable, Dict, Iterable, Mapping, Optional, Sequence, Union

import numpy as np

from . import _native
from ._native import FormationError

__all__ = ["FormationError", "Run", "Sweep", "check", "read", "run_agent", "sim", "sweep"]

Scenario = Union[str, "os.PathLike[str]"]
Overrides = Union[None, Mapping[str, Any], Iterable[str]]


class Run:
    """One run: ``summary`` (the dict of summary.json) and ``timeseries``
    (timeseries.csv's columns in header order, each a float64 numpy array
    holding exactly the file's values). ``dir`` is the run directory when it
    was kept (``out=`` or :func:`read` of a directory), else None."""

    def __init__(self, summary: Dict[str, Any], timeseries: Dict[str, np.ndarray], dir: Optional[str]):
        self.summary = summary
        self.timeseries = timeseries
        self.dir = dir

    @property
    def failure(self) -> Optional[str]:
        """Why the run stopped early (the rows before it are kept), or None."""
        return self.summary.get("failure")

    def to_pandas(self):
        """The time series as a pandas DataFrame (needs pandas; the package does not)."""
        import pandas as pd

        return pd.DataFrame(self.timeseries)

    def __repr__(self) -> str:
        rows = len(self.timeseries.get("t", ()))
        return f"Run(scenario={self.summary.get('scenario')!r}, rows={rows}, columns={len(self.timeseries)}, dir={self.dir!r})"


class Sweep:
    """A robustness sweep: ``rows`` (sweep.csv's columns: floats as numpy
    arrays, text columns as lists), ``successes`` of ``runs``, and ``dir``
    (sweep.csv, sweep.png) when kept."""

    def __init__(self, rows: Dict[str, Any], successes: int, runs: int, dir: Optional[str]):
        self.rows = rows
        self.successes = successes
        self.runs = runs
        self.dir = dir

    @property
    def success_rate(self) -> float:
        return self.successes / self.runs if self.runs else 0.0

    def __repr__(self) -> str:
        return f"Sweep(successes={self.successes}, runs={self.runs}, dir={self.dir!r})"


def _source(scenario: Scenario) -> "tuple[str, bool]":
    """(path or text, is_text): a path-like or an existing file is a path; a
    string with a newline, or one that parses as TOML key = value, is TOML
    text; anything else is a path (and reading it reports it missing)."""
    if isinstance(scenario, os.PathLike):
        return os.fspath(scenario), False
    if not isinstance(scenario, str):
        raise TypeError(f"scenario: a path or TOML text, not {type(scenario).__name__}")
    if "\n" in scenario or ("=" in scenario and not os.path.exists(scenario)):
        return scenario, True
    return scenario, False


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return value
    if isinstance(value, np.generic):
        return _toml_value(value.item())
    if isinstance(value, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(v) if not isinstance(v, str) else json.dumps(v) for v in value) + "]"
    raise TypeError(f"overrides: cannot write {type(value).__name__} {value!r} as a TOML value")


def _overrides(overrides: Overrides) -> "list[str]":
    """``{"controller.k_c": 100}`` or ``["controller.k_c=100"]`` as the
    ``--set KEY=VALUE`` strings the scenario loader checks."""
    if overrides is None:
        return []
    if isinstance(overrides, Mapping):
        return [f"{k}={_toml_value(v)}" for k, v in overrides.items()]
    if isinstance(overrides, str):
        return [overrides]
    return [str(s) for s in overrides]


def _read_columns(path: str) -> Dict[str, np.ndarray]:
    return {name: np.frombuffer(data, dtype=np.float64) for name, data in _native.read_timeseries(path)}


def _read_run(dir: str, keep: bool) -> Run:
    with open(os.path.join(dir, _native.SUMMARY_FILE), encoding="utf-8") as f:
        summary = json.load(f)
    columns = _read_columns(os.path.join(dir, _native.TIMESERIES_FILE))
    return Run(summary, columns, dir if keep else None)


def sim(
    scenario: Scenario,
    horizon: Optional[float] = None,
    overrides: Overrides = None,
    *,
    out: Optional[str] = None,
    record: Optional[str] = None,
    threads: int = 1,
) -> Run:
    """Runs ``scenario`` (a TOML file or TOML text) in-process, as
    ``formation sim``: ``horizon`` replaces ``[time] horizon``; ``overrides``
    are ``--set`` settings (``{"controller.k_c": 100, "agents.1.delay": 0.1}``);
    ``out`` keeps the run directory (else a temporary one is removed);
    ``record`` also writes an MCAP recording. A run that stops early is
    returned with ``run.failure`` set, as the CLI keeps its rows."""
    source, is_text = _source(scenario)
    sets = _overrides(overrides)
    if out is not None:
        _native.sim(source, is_text, os.fspath(out), horizon, sets, record and os.fspath(record), threads)
        return _read_run(os.fspath(out), keep=True)
    with tempfile.TemporaryDirectory(prefix="formation-sim-") as tmp:
        _native.sim(source, is_text, tmp, horizon, sets, record and os.fspath(record), threads)
        return _read_run(tmp, keep=False)


def check(scenario: Scenario, horizon: Optional[float] = None, overrides: Overrides = None) -> Dict[str, Any]:
    """Validates ``scenario`` as ``formation check``; returns its name, run
    id, agents, dim, edges (1-based), steps, control period, horizon, σ*,
    whether it has ``[network]``, and its warnings. Raises FormationError."""
    source, is_text = _source(scenario)
    return _native.check(source, is_text, horizon, _overrides(overrides))


def _read_csv(path: str) -> Dict[str, Any]:
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    header, body = rows[0], rows[1:]
    out: Dict[str, Any] = {}
    for k, name in enumerate(header):
        values = [r[k] for r in body]
        try:
            out[name] = np.array([float(v) for v in values], dtype=np.float64)
        except ValueError:
            out[name] = values
    return out


def sweep(
    scenario: Scenario,
    runs: int,
    seed: Optional[int] = None,
    horizon: Optional[float] = None,
    overrides: Overrides = None,
    *,
    out: Optional[str] = None,
    threads: Optional[int] = None,
    pos_range: Optional[float] = None,
    vel_range: Optional[float] = None,
    delay_max: Optional[float] = None,
    param_range: Optional[float] = None,
    keep_delays: bool = False,
    success_ade: Optional[float] = None,
    success_sigma: Optional[float] = None,
) -> Sweep:
    """The seeded robustness sweep of ``formation sweep --runs``: the same
    options (``None``: the CLI's default), the same sweep.csv."""
    source, is_text = _source(scenario)
    args = (runs, seed, horizon, _overrides(overrides), threads, pos_range, vel_range, delay_max, param_range,
            keep_delays, success_ade, success_sigma)

    def go(dir: str, keep: bool) -> Sweep:
        ok, n, csv_path = _native.sweep(source, is_text, dir, *args)
        return Sweep(_read_csv(os.fspath(csv_path)), ok, n, dir if keep else None)

    if out is not None:
        return go(os.fspath(out), True)
    with tempfile.TemporaryDirectory(prefix="formation-sweep-") as tmp:
        return go(tmp, False)


def read(path: str, out: Optional[str] = None) -> Run:
    """A run directory (timeseries.csv, summary.json) as a :class:`Run`; or
    a ``sim``/``launch``/``plant --record`` MCAP file, whose run directory is
    rebuilt byte for byte (into ``out`` when given, else a temporary one) as
    ``formation plot FILE.mcap`` does."""
    path = os.fspath(path)
    if os.path.isdir(path):
        return _read_run(path, keep=True)
    if out is not None:
        _native.rebuild_mcap(path, os.fspath(out))
        return _read_run(os.fspath(out), keep=True)
    with tempfile.TemporaryDirectory(prefix="formation-mcap-") as tmp:
        _native.rebuild_mcap(path, tmp)
        return _read_run(tmp, keep=False)


Control = Callable[[Dict[str, Any], np.ndarray], Any]


def run_agent(
    run: str,
    agent_id: int,
    endpoint: Optional[str] = None,
    control: Optional[Control] = None,
    *,
    mode: Optional[str] = None,
    zenoh_config: Optional[str] = None,
    startup_timeout: float = 30.0,
    step_timeout: float = 10.0,
) -> Dict[str, int]:
    """Takes part in the live lockstep run ``run`` as agent ``agent_id``,
    as ``formation agent --id I --run RUN --endpoint E`` does: it asks the
    plant at ``endpoint`` (default tcp/127.0.0.1:7447) for its configuration,
    passes the startup barrier, and sends one control per step until the run
    ends; returns the messages it dropped (``total``, ``inbox_overflow``).

    With ``control``, each step calls ``control(inputs, u)`` with the step's
    inputs (a dict: ``agent``, ``step``, ``t``, own ``p`` and ``v``,
    ``neighbors`` as dicts of ``id``, ``p``, ``v``, desired ``distance`` and
    ``offset``, the leader's ``e_r``, ``e_r_dot``, ``v_r``, and the law's
    ``s``, ``c``, ``w_norm``, ``control_period``) and ``u``, the project's
    own control (a numpy array); what it returns (one number per axis; None:
    ``u`` as it left it) is sent instead. Returning ``u`` gives the run
    ``formation sim`` gives, byte for byte. It is called from one of the
    Rust side's threads, with the GIL taken for the call.

    A run that does not exist (no plant answers within ``startup_timeout``),
    an id already running or out of range, raise FormationError with the
    plant's reason; an exception in ``control`` stops the agent (and so the
    run) and is the FormationError's ``__cause__``."""
    return _native.run_agent(
        run, agent_id, endpoint, control, mode, zenoh_config and os.fspath(zenoh_config), startup_timeout, step_timeout
    )

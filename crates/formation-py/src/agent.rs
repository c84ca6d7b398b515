//! `formation.run_agent`: this Python process takes part in a live lockstep
//! run as agent i, through `formation_node::node::run_agent_with` (the very
//! join, startup barrier, wire and configuration from the plant of
//! `formation agent`), with a Python callable as the control hook.

use crate::error;
use formation_core::control_hook::{ControlHook, ControlInputs};
use formation_core::messages::Clock;
use formation_runtime::net::{NetFlags, Role};
use formation_runtime::node::{self, NodeOptions, RestartOptions, SetupSource};
use formation_runtime::output::DEFAULT_OVERRUN_LIMIT;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// A Python `control(inputs, u)` as the agent's [`ControlHook`]. The first
/// exception it raises is kept, so that `run_agent` re-raises it as it was.
struct PyControl {
    control: Py<PyAny>,
    array: Py<PyAny>,
    raised: Arc<Mutex<Option<PyErr>>>,
}

impl PyControl {
    fn call(&self, py: Python<'_>, inputs: &ControlInputs<'_>, u: &mut [f64]) -> PyResult<()> {
        let array = self.array.bind(py);
        let vector = |v: &[f64]| array.call1((v.to_vec(),));
        let d = PyDict::new(py);
        let own = inputs.own;
        d.set_item("agent", own.agent)?;
        d.set_item("step", own.step)?;
        d.set_item("t", own.t)?;
        d.set_item("p", vector(&own.p)?)?;
        d.set_item("v", vector(&own.v)?)?;
        let neighbors = PyList::empty(py);
        for (spec, st) in inputs.config.neighbors.iter().zip(inputs.neighbors) {
            let n = PyDict::new(py);
            n.set_item("id", st.agent)?;
            n.set_item("p", vector(&st.p)?)?;
            n.set_item("v", vector(&st.v)?)?;
            n.set_item("distance", spec.distance)?;
            n.set_item("offset", vector(&spec.offset)?)?;
            neighbors.append(n)?;
        }
        d.set_item("neighbors", neighbors)?;
        let b = inputs.broadcast;
        d.set_item("e_r", vector(&b.e_r)?)?;
        d.set_item("e_r_dot", vector(&b.e_r_dot)?)?;
        d.set_item("v_r", vector(&b.v_r)?)?;
        d.set_item("s", vector(inputs.s)?)?;
        d.set_item("c", inputs.c)?;
        d.set_item("w_norm", inputs.w_norm)?;
        d.set_item("control_period", inputs.config.control_period)?;
        let given = vector(u)?;
        let returned = self.control.bind(py).call1((d, &given))?;
        // None: the u passed, as the callable left it (changed in place or not).
        let result = if returned.is_none() { given } else { returned };
        let values: Vec<f64> = array.call1((result,))?.call_method0("ravel")?.call_method0("tolist")?.extract()?;
        if values.len() != u.len() {
            return Err(pyo3::exceptions::PyValueError::new_err(format!(
                "control returned {} values; agent {} is {}-D and needs {}",
                values.len(),
                own.agent,
                u.len(),
                u.len()
            )));
        }
        u.copy_from_slice(&values);
        Ok(())
    }
}

impl ControlHook for PyControl {
    fn control(&mut self, inputs: &ControlInputs<'_>, u: &mut [f64]) -> Result<(), String> {
        Python::attach(|py| {
            self.call(py, inputs, u).map_err(|e| {
                let message = format!("control raised {e}");
                let mut raised = self.raised.lock().unwrap_or_else(|p| p.into_inner());
                raised.get_or_insert(e);
                message
            })
        })
    }
}

fn seconds(name: &str, value: f64) -> PyResult<Duration> {
    if value.is_finite() && value > 0.0 {
        Ok(Duration::from_secs_f64(value))
    } else {
        Err(error(format!("{name} {value}: must be a positive number of seconds")))
    }
}

/// Joins run `run` as agent `agent_id` at `endpoint` (the plant's; default
/// tcp/127.0.0.1:7447) and runs it to the end; returns the messages it
/// dropped by verdict. With `control`, every control goes through
/// `control(inputs, u)` first.
#[pyfunction]
#[pyo3(signature = (run, agent_id, endpoint=None, control=None, mode=None, zenoh_config=None, startup_timeout=30.0,
    step_timeout=10.0))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn run_agent<'py>(
    py: Python<'py>,
    run: String,
    agent_id: i64,
    endpoint: Option<String>,
    control: Option<Py<PyAny>>,
    mode: Option<String>,
    zenoh_config: Option<PathBuf>,
    startup_timeout: f64,
    step_timeout: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let id = u32::try_from(agent_id)
        .ok()
        .filter(|&i| i >= 1)
        .ok_or_else(|| error(format!("agent_id {agent_id}: agent ids are 1-based")))?;
    let mode = mode.map(|m| m.parse()).transpose().map_err(error)?;
    let flags = NetFlags { run: Some(run), endpoint, mode, zenoh_config, ..NetFlags::default() };
    let opts = NodeOptions {
        zenoh: flags.zenoh(Role::Other).map_err(error)?,
        run: flags.run_id(None).map_err(error)?,
        startup_timeout: seconds("startup_timeout", startup_timeout)?,
        step_timeout: seconds("step_timeout", step_timeout)?,
        restart: RestartOptions::default(),
        clock: Clock::Lockstep,
        overrun_limit: DEFAULT_OVERRUN_LIMIT,
        tick: Default::default(),
    };
    let raised = Arc::new(Mutex::new(None));
    let hook = match control {
        Some(control) => {
            if !control.bind(py).is_callable() {
                return Err(pyo3::exceptions::PyTypeError::new_err("control: a callable control(inputs, u)"));
            }
            let array = py.import("numpy")?.getattr("array")?.unbind();
            Some(Box::new(PyControl { control, array, raised: Arc::clone(&raised) }) as Box<dyn ControlHook>)
        }
        None => None,
    };
    let source = SetupSource::Plant;
    let result = py.detach(move || match hook {
        Some(hook) => node::run_agent_with(id, &source, &opts, hook),
        None => node::run_agent(id, &source, &opts),
    });
    match result {
        Ok(drops) => {
            let d = PyDict::new(py);
            d.set_item("total", drops.total())?;
            d.set_item("inbox_overflow", drops.inbox_overflow)?;
            Ok(d)
        }
        Err(e) => {
            // The callable's own exception, when it is why the agent stopped.
            if let Some(err) = raised.lock().unwrap_or_else(|p| p.into_inner()).take() {
                let wrapped = error(e);
                wrapped.set_cause(py, Some(err));
                return Err(wrapped);
            }
            Err(error(e))
        }
    }
}

//! Your own control law in the loop: a [`ControlHook`] sees every step's
//! inputs and the control u_i the project's law computed from them, and
//! may change u_i before the agent sends it.
//!
//! The hook runs inside [`crate::controller::AgentController`], after eq.
//! (15_26) and the NN update (15_27), so it works in every driver alike:
//! the in-process engine, the network model and an agent process over Zenoh
//! (`formation_node::node::run_agent_with`). The controller's own state
//! (Ŵ_i, the Υ_i window) still evolves with the paper's law; only the
//! control sent changes. With the delay-robust variant the hooked u_i is
//! the one its prediction and observer take as sent. A hook that leaves u_i
//! as it is gives the same run, byte for byte.
//!
//! ```
//! use formation_core::control_hook::{ControlHook, ControlInputs};
//!
//! /// Adds damping on the agent's own velocity to the paper's control.
//! struct Damping(f64);
//!
//! impl ControlHook for Damping {
//!     fn control(&mut self, inputs: &ControlInputs<'_>, u: &mut [f64]) -> Result<(), String> {
//!         for (u, v) in u.iter_mut().zip(&inputs.own.v) {
//!             *u -= self.0 * v;
//!         }
//!         Ok(())
//!     }
//! }
//! ```

use crate::controller::AgentConfig;
use crate::messages::{AgentState, LeaderBroadcast};
use std::sync::{Arc, Mutex};

/// What agent i's control of one step was computed from, and what the
/// project's law made of it besides u_i.
#[derive(Debug, Clone, Copy)]
pub struct ControlInputs<'a> {
    /// The agent's configuration: its id, gains, neighbours and desired distances.
    pub config: &'a AgentConfig,
    /// Its own state at the step (its `step` and `t` are the step's).
    pub own: &'a AgentState,
    /// Its neighbours' states, in the order of `config.neighbors`.
    pub neighbors: &'a [&'a AgentState],
    /// The leader's broadcast (e_r, ė_r, v_r).
    pub broadcast: &'a LeaderBroadcast,
    /// The law's sliding variable s_i (eq. 10).
    pub s: &'a [f64],
    /// The law's adaptive gain c_i (eq. C).
    pub c: f64,
    /// ‖Ŵ_i‖_F after this step's update (eq. 15_27).
    pub w_norm: f64,
}

/// A control law plugged into an agent: called once per control the agent
/// sends, with `u` holding the project's u_i (one value per axis); what it
/// leaves in `u` is sent. An `Err` stops the agent (and so the run) with
/// the message. Runs on whatever thread drives the agent, hence `Send`.
pub trait ControlHook: Send {
    /// Changes `u` (or leaves it) for the step described by `inputs`.
    fn control(&mut self, inputs: &ControlInputs<'_>, u: &mut [f64]) -> Result<(), String>;
}

impl<F> ControlHook for F
where
    F: FnMut(&ControlInputs<'_>, &mut [f64]) -> Result<(), String> + Send,
{
    fn control(&mut self, inputs: &ControlInputs<'_>, u: &mut [f64]) -> Result<(), String> {
        self(inputs, u)
    }
}

/// The hook a controller holds: shared by its clones (a controller is
/// cloned whole, and a hook has no general copy).
#[derive(Clone)]
pub(crate) struct HookSlot(pub(crate) Arc<Mutex<Box<dyn ControlHook>>>);

impl std::fmt::Debug for HookSlot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("HookSlot(dyn ControlHook)")
    }
}

//! How a process of a run reaches the others: its connection settings as
//! plain fields (the CLI fills them from its flags) and the Zenoh options
//! and run id they make. One place for these rules: the process commands
//! use them, and `launch` checks its children's settings with them.

use crate::keys::{RunId, RunIdError};
use crate::session::{self, ConfigFile, Mode, SessionError, ZenohOptions};
use formation_core::scenario::Scenario;
use std::path::{Path, PathBuf};

/// The rendezvous endpoint when no `--endpoint` names one.
pub const DEFAULT_ENDPOINT: &str = "tcp/127.0.0.1:7447";

/// The plant listens on the run's endpoint; the others connect there.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// The plant.
    Plant,
    /// The leader, an agent, or a tool acting as one.
    Other,
}

/// Why connection settings cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    /// The configuration file or the endpoints.
    #[error(transparent)]
    Session(#[from] SessionError),
    /// A `--run` that is no run id.
    #[error("--run: {0}")]
    Run(RunIdError),
    /// No `--run` and no scenario to take it from.
    #[error("--run: needed without a scenario file (the run id the plant serves)")]
    NoRun,
    /// No free loopback port.
    #[error("binding a loopback port: {0}")]
    Loopback(std::io::Error),
    /// The bound port could not be read back.
    #[error(transparent)]
    LocalAddr(std::io::Error),
}

/// A process's connection settings (`--run`, `--endpoint`, `--connect`,
/// `--listen`, `--mode`, `--zenoh-config`; `None` or empty: not given).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct NetFlags {
    /// Run id (default: the scenario's).
    pub run: Option<String>,
    /// The run's rendezvous endpoint (default [`DEFAULT_ENDPOINT`]).
    pub endpoint: Option<String>,
    /// Further endpoints to connect to.
    pub connect: Vec<String>,
    /// Endpoints this process listens on.
    pub listen: Vec<String>,
    /// Peer or client (default the file's, else peer).
    pub mode: Option<Mode>,
    /// A Zenoh configuration file; the other settings win over it.
    pub zenoh_config: Option<PathBuf>,
}

/// The configuration file, loaded and checked, and the mode: `mode`, else
/// the file's, else peer.
pub fn zenoh_base(file: Option<&Path>, mode: Option<Mode>) -> Result<(Option<ConfigFile>, Mode), SessionError> {
    let base = file.map(ConfigFile::load).transpose()?;
    let mode = mode.or(base.as_ref().and_then(ConfigFile::mode)).unwrap_or_default();
    Ok((base, mode))
}

impl NetFlags {
    /// The rendezvous endpoint.
    pub fn endpoint(&self) -> String {
        self.endpoint.clone().unwrap_or_else(|| DEFAULT_ENDPOINT.to_string())
    }

    /// This process's Zenoh options: the settings over the configuration file.
    pub fn zenoh(&self, role: Role) -> Result<ZenohOptions, SessionError> {
        let (base, mode) = zenoh_base(self.zenoh_config.as_deref(), self.mode)?;
        let flags_name_endpoints = self.endpoint.is_some() || !self.connect.is_empty() || !self.listen.is_empty();
        let options = match base.as_ref().and_then(ConfigFile::endpoints) {
            Some((listen, connect)) if !flags_name_endpoints => ZenohOptions { mode, listen, connect, base: None },
            _ => self.flag_endpoints(mode, role),
        };
        Ok(options.with_base(base))
    }

    /// Endpoints from the settings: the plant listens on the endpoint, the
    /// others connect there (peers also listen on a free loopback port, for gossip).
    fn flag_endpoints(&self, mode: Mode, role: Role) -> ZenohOptions {
        match mode {
            Mode::Client => {
                let mut connect = self.connect.clone();
                if connect.is_empty() {
                    connect.push(self.endpoint());
                }
                ZenohOptions::client(connect)
            }
            Mode::Peer => {
                let (mut listen, mut connect) = (self.listen.clone(), self.connect.clone());
                match role {
                    Role::Plant => {
                        if listen.is_empty() {
                            listen.push(self.endpoint());
                        }
                    }
                    Role::Other => {
                        if listen.is_empty() {
                            listen.push("tcp/127.0.0.1:0".to_string());
                        }
                        connect.insert(0, self.endpoint());
                    }
                }
                ZenohOptions::peer(listen, connect)
            }
        }
    }

    /// The run id: `run`, else the scenario's.
    pub fn run_id(&self, scenario: Option<&Scenario>) -> Result<RunId, NetError> {
        match (&self.run, scenario) {
            (Some(r), _) => RunId::new(r.clone()).map_err(NetError::Run),
            (None, Some(s)) => Ok(s.run.clone()),
            (None, None) => Err(NetError::NoRun),
        }
    }
}

/// A free loopback endpoint, for a run's rendezvous (tests bind only to 127.0.0.1).
pub fn free_loopback_endpoint() -> Result<String, NetError> {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").map_err(NetError::Loopback)?;
    Ok(session::loopback_endpoint(listener.local_addr().map_err(NetError::LocalAddr)?.port()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_plant_listens_on_the_endpoint_and_the_others_connect_there() {
        let flags = NetFlags { endpoint: Some("tcp/127.0.0.1:7500".into()), ..NetFlags::default() };
        let plant = flags.zenoh(Role::Plant).unwrap();
        assert_eq!((plant.listen, plant.connect), (vec!["tcp/127.0.0.1:7500".to_string()], vec![]));
        let other = flags.zenoh(Role::Other).unwrap();
        assert_eq!(other.listen, vec!["tcp/127.0.0.1:0".to_string()]);
        assert_eq!(other.connect, vec!["tcp/127.0.0.1:7500".to_string()]);
        let client = NetFlags { mode: Some(Mode::Client), ..NetFlags::default() }.zenoh(Role::Plant).unwrap();
        assert_eq!((client.mode, client.connect), (Mode::Client, vec![DEFAULT_ENDPOINT.to_string()]));
    }

    #[test]
    fn a_bad_run_id_names_the_flag() {
        let flags = NetFlags { run: Some("a b".into()), ..NetFlags::default() };
        assert!(flags.run_id(None).unwrap_err().to_string().starts_with("--run: invalid run id"));
        assert!(matches!(NetFlags::default().run_id(None), Err(NetError::NoRun)));
        assert!(free_loopback_endpoint().unwrap().starts_with("tcp/127.0.0.1:"));
    }
}

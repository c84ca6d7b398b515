//! A secure deployment (`formation certs`, `deploy/secure/`): a throw-away
//! certificate authority, one certificate per process, a `zenohd`
//! configuration with mutual TLS and access control, and one Zenoh client
//! configuration per process.
//!
//! Identity is the certificate's common name: `router`, `plant`, `leader`,
//! `agent-<i>`, `observer`, `operator`. The router admits only certificates signed by
//! the CA (mTLS) and allows each identity only its own part of the key space
//! (`default_permission: "deny"`; rules built from [`crate::keys::any_run`]):
//!
//! | identity   | may put                                  | may subscribe to                                   |
//! |------------|------------------------------------------|----------------------------------------------------|
//! | `plant`    | states, status, catch-ups                | controls, states, broadcast                        |
//! | `leader`   | the broadcast                            | agents' states, `plant/states`, its catch-up       |
//! | `agent-i`  | `agent/i/control`                        | `plant/states`, broadcast, its catch-up            |
//! | `observer` | nothing                                  | everything                                         |
//! | `operator` | nothing (but it may query `plant/event`: `formation event`) | everything                |
//!
//! plus each process's own liveliness token, the plant's setup queryable and
//! each process's own setup query. Every process is a client of the router:
//! in peer mode, gossip would let peers connect around it (zenoh #2137).
//!
//! The CA's private key is never written: to add a process, make a new set.

use crate::keys::{any_run, Process, Topic};
use serde_json::{json, Value};
use std::path::{Path, PathBuf};

/// Why a certificate set could not be made.
#[derive(Debug, thiserror::Error)]
pub enum SecureError {
    /// Certificate generation failed.
    #[error("generating the certificate of {name}: {reason}")]
    Certificate {
        /// The identity.
        name: String,
        /// rcgen's message.
        reason: String,
    },
    /// A file could not be written.
    #[error("{}: {cause}", path.display())]
    Write {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        cause: std::io::Error,
    },
    /// The directory already holds a certificate set.
    #[error("{}: already holds a certificate set (ca.pem); give --force to replace it", dir.display())]
    Exists {
        /// The directory.
        dir: PathBuf,
    },
    /// The router endpoint is not `tls/HOST:PORT`.
    #[error("router endpoint {0:?}: expected tls/HOST:PORT (the router listens there, every process connects there)")]
    RouterEndpoint(String),
    /// No agents.
    #[error("--agents 0: a run has at least one agent")]
    NoAgents,
}

/// The certificate common name of a process: `plant`, `leader`, `agent-<i>`.
pub fn identity(process: Process) -> String {
    match process {
        Process::Plant => "plant".into(),
        Process::Leader => "leader".into(),
        Process::Agent(i) => format!("agent-{i}"),
    }
}

/// The identity of a process that only watches (`tap`, `topics`, recorders).
pub const OBSERVER: &str = "observer";
/// The identity that may change a running run (`formation event`): an
/// observer that may also query the plant's `plant/event`.
pub const OPERATOR: &str = "operator";
/// The identity of the router.
pub const ROUTER: &str = "router";

/// Where a certificate set lives and what it serves.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Layout {
    /// The directory, as the configurations will name it (relative paths
    /// resolve against each process's working directory).
    pub dir: PathBuf,
    /// The router's endpoint, `tls/HOST:PORT`: it listens there, the
    /// processes connect there, and its certificate is issued for HOST.
    pub router: String,
    /// Number of agents (identities `agent-1` … `agent-N`).
    pub agents: u32,
}

impl Layout {
    /// Checks the router endpoint and the agent count.
    pub fn new(dir: PathBuf, router: String, agents: u32) -> Result<Self, SecureError> {
        if agents == 0 {
            return Err(SecureError::NoAgents);
        }
        router_host(&router)?;
        Ok(Self { dir, router, agents })
    }

    /// Every process identity, in a fixed order: plant, leader, agents, observer, operator.
    pub fn identities(&self) -> Vec<String> {
        let mut v = vec![identity(Process::Plant), identity(Process::Leader)];
        v.extend((1..=self.agents).map(|i| identity(Process::Agent(i))));
        v.push(OBSERVER.into());
        v.push(OPERATOR.into());
        v
    }

    fn file(&self, name: &str) -> String {
        self.dir.join(name).display().to_string()
    }

    /// The Zenoh client configuration of identity `name` (JSON5).
    pub fn process_config(&self, name: &str) -> String {
        let config = json!({
            "mode": "client",
            "connect": { "endpoints": [self.router] },
            "transport": { "link": { "tls": {
                "root_ca_certificate": self.file("ca.pem"),
                "connect_certificate": self.file(&format!("{name}.pem")),
                "connect_private_key": self.file(&format!("{name}.key")),
                "enable_mtls": true,
                "verify_name_on_connect": true,
            } } },
        });
        with_header(
            &format!("Zenoh client configuration of `{name}`: mutual TLS to the router, identity = certificate CN."),
            &config,
        )
    }

    /// The `zenohd` configuration: mTLS listener, access control (JSON5).
    pub fn router_config(&self) -> String {
        let (rules, subjects, policies) = self.access_control();
        let config = json!({
            "mode": "router",
            "listen": { "endpoints": [self.router] },
            "scouting": { "multicast": { "enabled": false } },
            "transport": { "link": { "tls": {
                "root_ca_certificate": self.file("ca.pem"),
                "listen_certificate": self.file(&format!("{ROUTER}.pem")),
                "listen_private_key": self.file(&format!("{ROUTER}.key")),
                "enable_mtls": true,
            } } },
            "access_control": {
                "enabled": true,
                "default_permission": "deny",
                "rules": rules,
                "subjects": subjects,
                "policies": policies,
            },
        });
        with_header(
            "zenohd configuration: mutual TLS only, and each certificate CN may do only its own part (docs: deploy/README.md).",
            &config,
        )
    }

    /// ACL rules, subjects and policies: one ingress rule set per identity,
    /// one egress rule (the router delivers the run's traffic to any
    /// identity; what reaches whom is decided by what each may subscribe to).
    fn access_control(&self) -> (Vec<Value>, Vec<Value>, Vec<Value>) {
        let alive_watch = |rules: &mut Vec<Value>, id: &str| {
            rules.push(rule(
                &format!("{id}-watch"),
                "ingress",
                &["declare_liveliness_subscriber", "liveliness_query"],
                vec![any_run::alive_all()],
            ));
        };
        let mut rules = vec![rule(
            "deliver",
            "egress",
            &[
                "put",
                "delete",
                "declare_subscriber",
                "declare_queryable",
                "query",
                "reply",
                "liveliness_token",
                "declare_liveliness_subscriber",
                "liveliness_query",
            ],
            vec![format!("{}/**", crate::keys::ROOT)],
        )];
        let mut subjects = Vec::new();
        let mut policies = Vec::new();
        for name in self.identities() {
            let mut own: Vec<Value> = Vec::new();
            let process = match name.as_str() {
                "plant" => Some(Process::Plant),
                "leader" => Some(Process::Leader),
                OBSERVER | OPERATOR => None,
                agent => agent.strip_prefix("agent-").and_then(|i| i.parse().ok()).map(Process::Agent),
            };
            match process {
                Some(Process::Plant) => {
                    own.push(rule(
                        "plant-put",
                        "ingress",
                        &["put"],
                        vec![
                            any_run::all_states(),
                            any_run::key(Topic::States),
                            any_run::key(Topic::Status),
                            any_run::all_agent_catch_ups(),
                            any_run::key(Topic::CatchUp(Process::Leader)),
                        ],
                    ));
                    own.push(rule(
                        "plant-subscribe",
                        "ingress",
                        &["declare_subscriber"],
                        vec![
                            any_run::all_controls(),
                            any_run::all_step_controls(),
                            any_run::all_states(),
                            any_run::key(Topic::States),
                            any_run::key(Topic::Broadcast),
                        ],
                    ));
                    own.push(rule(
                        "plant-serve",
                        "ingress",
                        &["declare_queryable", "reply"],
                        vec![any_run::setup_all(), any_run::plant_event()],
                    ));
                }
                Some(Process::Leader) => {
                    own.push(rule("leader-put", "ingress", &["put"], vec![any_run::key(Topic::Broadcast)]));
                    own.push(rule(
                        "leader-subscribe",
                        "ingress",
                        &["declare_subscriber"],
                        vec![
                            any_run::all_states(),
                            any_run::key(Topic::States),
                            any_run::key(Topic::CatchUp(Process::Leader)),
                        ],
                    ));
                    own.push(rule(
                        "leader-join",
                        "ingress",
                        &["query"],
                        vec![any_run::key(Topic::Setup(Process::Leader))],
                    ));
                }
                Some(Process::Agent(i)) => {
                    let id = &name;
                    own.push(rule(&format!("{id}-put"), "ingress", &["put"], vec![any_run::key(Topic::Control(i))]));
                    own.push(rule(
                        &format!("{id}-subscribe"),
                        "ingress",
                        &["declare_subscriber"],
                        vec![
                            any_run::key(Topic::States),
                            any_run::key(Topic::Broadcast),
                            any_run::key(Topic::CatchUp(Process::Agent(i))),
                        ],
                    ));
                    own.push(rule(
                        &format!("{id}-join"),
                        "ingress",
                        &["query"],
                        vec![any_run::key(Topic::Setup(Process::Agent(i)))],
                    ));
                }
                None => {
                    own.push(rule(
                        &format!("{name}-subscribe"),
                        "ingress",
                        &["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
                        vec![format!("{}/**", crate::keys::ROOT)],
                    ));
                    if name == OPERATOR {
                        own.push(rule("operator-event", "ingress", &["query"], vec![any_run::plant_event()]));
                    }
                }
            }
            if let Some(p) = process {
                own.push(rule(&format!("{name}-token"), "ingress", &["liveliness_token"], vec![any_run::alive(p)]));
                alive_watch(&mut own, &name);
            }
            let mut rule_ids: Vec<Value> = own.iter().map(|r| r["id"].clone()).collect();
            rule_ids.push(json!("deliver"));
            subjects.push(json!({ "id": name, "cert_common_names": [name] }));
            policies.push(json!({ "id": name, "rules": rule_ids, "subjects": [name] }));
            rules.extend(own);
        }
        (rules, subjects, policies)
    }

    /// Makes the CA and every certificate and key, and writes them with the
    /// router's and every process's configuration into `dir` (created if
    /// needed; private keys readable by their owner only). Returns the files.
    pub fn write(&self, out: &Path, force: bool) -> Result<Vec<PathBuf>, SecureError> {
        if !force && out.join("ca.pem").exists() {
            return Err(SecureError::Exists { dir: out.to_path_buf() });
        }
        std::fs::create_dir_all(out).map_err(|cause| SecureError::Write { path: out.to_path_buf(), cause })?;
        let host = router_host(&self.router)?;
        let ca_name = "formation throw-away CA";
        let cert_err = |name: &str| {
            let name = name.to_owned();
            move |e: rcgen::Error| SecureError::Certificate { name: name.clone(), reason: e.to_string() }
        };
        let ca_key = rcgen::KeyPair::generate().map_err(cert_err(ca_name))?;
        let mut ca_params = rcgen::CertificateParams::new(Vec::<String>::new()).map_err(cert_err(ca_name))?;
        ca_params.distinguished_name.push(rcgen::DnType::CommonName, ca_name);
        ca_params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
        ca_params.key_usages = vec![rcgen::KeyUsagePurpose::KeyCertSign, rcgen::KeyUsagePurpose::CrlSign];
        let ca = rcgen::CertifiedIssuer::self_signed(ca_params, ca_key).map_err(cert_err(ca_name))?;
        let mut written = Vec::new();
        let mut put = |name: &str, text: &str, secret: bool| -> Result<(), SecureError> {
            let path = out.join(name);
            write_file(&path, text, secret).map_err(|cause| SecureError::Write { path: path.clone(), cause })?;
            written.push(path);
            Ok(())
        };
        put("ca.pem", &ca.pem(), false)?;
        let mut names = vec![ROUTER.to_string()];
        names.extend(self.identities());
        for name in &names {
            // The router's certificate names the host processes connect to
            // (they verify it); the processes' name themselves.
            let sans = if name == ROUTER { vec![host.clone()] } else { vec![name.clone()] };
            let key = rcgen::KeyPair::generate().map_err(cert_err(name))?;
            let mut params = rcgen::CertificateParams::new(sans).map_err(cert_err(name))?;
            params.distinguished_name.push(rcgen::DnType::CommonName, name.as_str());
            params.key_usages = vec![rcgen::KeyUsagePurpose::DigitalSignature];
            params.extended_key_usages =
                vec![rcgen::ExtendedKeyUsagePurpose::ServerAuth, rcgen::ExtendedKeyUsagePurpose::ClientAuth];
            let cert = params.signed_by(&key, &ca).map_err(cert_err(name))?;
            put(&format!("{name}.pem"), &cert.pem(), false)?;
            put(&format!("{name}.key"), &key.serialize_pem(), true)?;
        }
        put(&format!("{ROUTER}.json5"), &self.router_config(), false)?;
        for name in self.identities() {
            put(&format!("{name}.json5"), &self.process_config(&name), false)?;
        }
        Ok(written)
    }
}

/// One ACL rule (allow).
fn rule(id: &str, flow: &str, messages: &[&str], key_exprs: Vec<String>) -> Value {
    json!({ "id": id, "permission": "allow", "flows": [flow], "messages": messages, "key_exprs": key_exprs })
}

fn with_header(comment: &str, config: &Value) -> String {
    let body = serde_json::to_string_pretty(config).expect("a JSON value always serializes");
    format!("// Generated by `formation certs`. {comment}\n{body}\n")
}

/// HOST of `tls/HOST:PORT` (brackets of an IPv6 address removed).
fn router_host(endpoint: &str) -> Result<String, SecureError> {
    let bad = || SecureError::RouterEndpoint(endpoint.to_owned());
    let address = endpoint.strip_prefix("tls/").ok_or_else(bad)?;
    let (host, port) = address.rsplit_once(':').ok_or_else(bad)?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    if host.is_empty() || port.parse::<u16>().is_err() {
        return Err(bad());
    }
    Ok(host.to_owned())
}

fn write_file(path: &Path, text: &str, secret: bool) -> std::io::Result<()> {
    use std::io::Write;
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create(true).truncate(true);
    #[cfg(unix)]
    if secret {
        use std::os::unix::fs::OpenOptionsExt;
        options.mode(0o600);
    }
    #[cfg(not(unix))]
    let _ = secret;
    let mut file = options.open(path)?;
    file.write_all(text.as_bytes())?;
    file.sync_all()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Runs `f` on its own thread and fails the test if it takes longer than
    /// `limit`, so a Zenoh hang cannot hang the test suite.
    fn with_deadline<F: FnOnce() + Send + 'static>(limit: std::time::Duration, f: F) {
        let (tx, rx) = std::sync::mpsc::channel();
        let handle = std::thread::spawn(move || {
            f();
            let _ = tx.send(());
        });
        match rx.recv_timeout(limit) {
            Ok(()) => handle.join().unwrap(),
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => {
                std::panic::resume_unwind(handle.join().unwrap_err())
            }
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => panic!("test exceeded {limit:?}"),
        }
    }

    fn free_loopback_port() -> u16 {
        std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
    }

    /// Every protocol in the node's SUPPORTED_PROTOCOLS is compiled in: a
    /// listener opens on each (TLS with a throw-away certificate set written
    /// by [`Layout`]).
    #[test]
    fn every_supported_protocol_opens_a_listener() {
        with_deadline(std::time::Duration::from_secs(60), || {
            let dir = std::env::temp_dir().join(format!("formation-protocols-{}", std::process::id()));
            let port = free_loopback_port();
            let tls = format!("tls/127.0.0.1:{port}");
            let layout = Layout::new(dir.clone(), tls.clone(), 1).unwrap();
            layout.write(&dir, true).unwrap();
            let file = |name: &str| serde_json::Value::from(dir.join(name).display().to_string());
            let tls_listener = serde_json::json!({ "transport": { "link": { "tls": {
                "root_ca_certificate": file("ca.pem"),
                "listen_certificate": file("router.pem"),
                "listen_private_key": file("router.key"),
            } } } });
            let listener_file = dir.join("tls-listener.json5");
            std::fs::write(&listener_file, tls_listener.to_string()).unwrap();
            let base = crate::session::ConfigFile::load(&listener_file).unwrap();
            for protocol in crate::session::SUPPORTED_PROTOCOLS {
                let endpoint = match *protocol {
                    "tcp" => crate::session::loopback_endpoint(free_loopback_port()),
                    "unixsock-stream" => format!("unixsock-stream/{}", dir.join("s.sock").display()),
                    "tls" => tls.clone(),
                    other => panic!("no listener test for {other}"),
                };
                let session = crate::session::ZenohOptions::peer(vec![endpoint.clone()], vec![])
                    .with_base(Some(base.clone()))
                    .open()
                    .unwrap_or_else(|e| panic!("{endpoint}: {e}"));
                zenoh::Wait::wait(session.close()).unwrap();
            }
            std::fs::remove_dir_all(&dir).unwrap();
        });
    }

    fn shipped() -> Layout {
        Layout::new(PathBuf::from("deploy/secure"), "tls/127.0.0.1:7447".into(), 4).unwrap()
    }

    /// deploy/secure/*.json5 are what `formation certs --out deploy/secure
    /// --agents 4` writes: the committed files cannot drift from the code.
    #[test]
    fn shipped_configurations_are_the_generated_ones() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../deploy/secure");
        let layout = shipped();
        let read = |name: &str| {
            let path = root.join(format!("{name}.json5"));
            std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        };
        assert_eq!(read(ROUTER), layout.router_config(), "router.json5 differs from the generator");
        for name in layout.identities() {
            assert_eq!(read(&name), layout.process_config(&name), "{name}.json5 differs from the generator");
        }
    }

    #[test]
    fn generated_configurations_are_zenoh_configurations() {
        let layout = shipped();
        zenoh::Config::from_json5(&layout.router_config()).expect("router.json5");
        for name in layout.identities() {
            zenoh::Config::from_json5(&layout.process_config(&name)).unwrap_or_else(|e| panic!("{name}: {e}"));
        }
    }

    /// The rules say what the module's table says, and no more.
    #[test]
    fn only_agent_i_may_put_its_control_and_observers_put_nothing() {
        let layout = shipped();
        let (rules, _, policies) = layout.access_control();
        let puts_of = |who: &str| -> Vec<String> {
            let policy = policies.iter().find(|p| p["id"] == who).unwrap();
            let mut keys = Vec::new();
            for id in policy["rules"].as_array().unwrap() {
                let rule = rules.iter().find(|r| &r["id"] == id).unwrap();
                let ingress_put = rule["flows"] == json!(["ingress"])
                    && rule["messages"].as_array().unwrap().iter().any(|m| m == "put" || m == "delete");
                if ingress_put {
                    keys.extend(rule["key_exprs"].as_array().unwrap().iter().map(|k| k.as_str().unwrap().to_owned()));
                }
            }
            keys
        };
        assert_eq!(puts_of("agent-3"), ["formation/*/agent/3/control"]);
        assert_eq!(puts_of("leader"), ["formation/*/leader/broadcast"]);
        assert!(puts_of("observer").is_empty());
        assert!(puts_of("plant").contains(&"formation/*/agent/*/state".to_string()));
        // Nobody but the plant puts states.
        for who in ["leader", "agent-1", "agent-4", "observer"] {
            assert!(!puts_of(who).iter().any(|k| k.ends_with("/state")), "{who}");
        }
        // Rule ids are unique (zenohd refuses duplicates).
        let mut ids: Vec<&str> = rules.iter().map(|r| r["id"].as_str().unwrap()).collect();
        ids.sort();
        let before = ids.len();
        ids.dedup();
        assert_eq!(ids.len(), before);
    }

    #[test]
    fn router_endpoint_must_be_tls_host_port() {
        assert_eq!(router_host("tls/127.0.0.1:7447").unwrap(), "127.0.0.1");
        assert_eq!(router_host("tls/[::1]:7447").unwrap(), "::1");
        assert_eq!(router_host("tls/router.lan:1").unwrap(), "router.lan");
        for bad in ["tcp/127.0.0.1:7447", "tls/127.0.0.1", "tls/:7447", "tls/h:port", "127.0.0.1:7447"] {
            assert!(matches!(router_host(bad), Err(SecureError::RouterEndpoint(_))), "{bad}");
        }
        assert!(matches!(Layout::new("d".into(), "tls/h:1".into(), 0), Err(SecureError::NoAgents)));
    }

    #[test]
    fn a_certificate_set_is_written_with_private_keys_for_the_owner_only() {
        let dir = std::env::temp_dir().join(format!("formation-certs-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let layout = Layout::new(dir.clone(), "tls/127.0.0.1:7447".into(), 2).unwrap();
        let files = layout.write(&dir, false).unwrap();
        // ca.pem, then router/plant/leader/agent-1/agent-2/observer/operator .pem+.key, then 7 configs.
        assert_eq!(files.len(), 1 + 2 * 7 + 7);
        for name in ["ca.pem", "agent-2.pem", "agent-2.key", "router.json5", "observer.json5", "operator.json5"] {
            assert!(dir.join(name).is_file(), "{name}");
        }
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(dir.join("plant.key")).unwrap().permissions().mode();
            assert_eq!(mode & 0o077, 0, "plant.key is readable by others: {mode:o}");
        }
        assert!(std::fs::read_to_string(dir.join("leader.pem")).unwrap().starts_with("-----BEGIN CERTIFICATE-----"));
        // A second run does not replace the set unless forced.
        assert!(matches!(layout.write(&dir, false), Err(SecureError::Exists { .. })));
        layout.write(&dir, true).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

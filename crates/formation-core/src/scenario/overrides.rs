//! `--set KEY=VALUE` over a scenario's TOML document
//! ([`super::Scenario::from_toml_with`]).

use toml::{Table, Value};

/// Applies one `KEY=VALUE` to `doc`; the reason when it cannot.
pub(super) fn apply(doc: &mut Table, set: &str) -> Result<(), String> {
    let Some((key, value)) = set.split_once('=') else {
        return Err("expected KEY=VALUE, e.g. controller.k_c=100".into());
    };
    let path = segments(key.trim())?;
    let value = parse_value(value.trim());
    let (last, parents) = path.split_last().ok_or("an empty KEY")?;
    let mut at = Slot::Table(doc);
    let mut walked = String::new();
    for seg in parents {
        at = at.child(seg, &walked)?;
        walked = join(&walked, seg);
    }
    at.set(last, value, &walked)
}

/// A place in the document: a table or an array.
enum Slot<'a> {
    Table(&'a mut Table),
    Array(&'a mut Vec<Value>),
}

impl<'a> Slot<'a> {
    /// The table or array at `seg` inside this one (a missing table is created).
    fn child(self, seg: &str, walked: &str) -> Result<Slot<'a>, String> {
        let v = match self {
            Slot::Table(t) => t.entry(seg.to_string()).or_insert_with(|| Value::Table(Table::new())),
            Slot::Array(a) => {
                let len = a.len();
                let i = index(seg, len, walked)?;
                &mut a[i]
            }
        };
        let here = join(walked, seg);
        match v {
            Value::Table(t) => Ok(Slot::Table(t)),
            Value::Array(a) => Ok(Slot::Array(a)),
            other => Err(format!("{here} is of type {}, not a table or an array", other.type_str())),
        }
    }

    /// Sets `seg` of this table or array to `value`.
    fn set(self, seg: &str, value: Value, walked: &str) -> Result<(), String> {
        match self {
            Slot::Table(t) => {
                t.insert(seg.to_string(), value);
            }
            Slot::Array(a) => {
                let len = a.len();
                let i = index(seg, len, walked)?;
                a[i] = value;
            }
        }
        Ok(())
    }
}

/// `a.b[2].c` → `a`, `b`, `2`, `c`.
fn segments(key: &str) -> Result<Vec<String>, String> {
    let mut out = Vec::new();
    for part in key.split('.') {
        let (name, rest) = part.split_once('[').map_or((part, ""), |(n, r)| (n, r));
        if !name.is_empty() {
            out.push(name.to_string());
        }
        for idx in rest.split('[').filter(|s| !s.is_empty()) {
            let Some(n) = idx.strip_suffix(']') else { return Err(format!("{key:?}: an unclosed `[`")) };
            out.push(n.to_string());
        }
        if name.is_empty() && rest.is_empty() {
            return Err(format!("{key:?}: an empty part"));
        }
    }
    Ok(out)
}

/// Index `seg` of an array of `len` entries at `walked`.
fn index(seg: &str, len: usize, walked: &str) -> Result<usize, String> {
    let i: usize = seg.parse().map_err(|_| format!("{walked} is an array: index it with a number, not {seg:?}"))?;
    if i >= len {
        return Err(format!("{walked} has {len} entries (indices 0 to {}); there is no {i}", len.saturating_sub(1)));
    }
    Ok(i)
}

fn join(walked: &str, seg: &str) -> String {
    if walked.is_empty() {
        seg.to_string()
    } else {
        format!("{walked}.{seg}")
    }
}

/// VALUE as TOML (`1e-3`, `true`, `[1, 2]`, `"s"`), else the bare word as a string.
fn parse_value(text: &str) -> Value {
    toml::from_str::<Table>(&format!("v = {text}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| Value::String(text.to_string()))
}

#[cfg(test)]
mod tests {
    use super::super::fixtures::PAPER;
    use super::super::Scenario;

    fn with(sets: &[&str]) -> Result<Scenario, super::super::ScenarioError> {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        Scenario::from_toml_with(PAPER, "paper.toml", &sets)
    }

    #[test]
    fn settings_change_the_scenario_as_the_file_would() {
        let base = Scenario::from_toml(PAPER, "paper.toml").unwrap();
        let s = with(&["controller.k_c=100", "agents.1.delay=0.1", "agents[2].p0=[0.5, 1]", "time.horizon=2"]).unwrap();
        assert_eq!(s.raw.controller.k_c, 100.0);
        assert_eq!(s.raw.agents[1].delay, 0.1);
        assert_eq!(s.raw.agents[2].p0, vec![0.5, 1.0]);
        assert_eq!(s.steps, 2000);
        assert_eq!(s.raw.agents[0], base.raw.agents[0], "nothing else moves");
        // A table the file lacks is created; a bare word is a string.
        let s = with(&["network.latency=0.001", "target.kind=fixed", "target.position=[0, 0]"]).unwrap();
        assert!(s.network.is_some());
        assert_eq!(s.target, crate::leader::Target::Fixed { position: vec![0.0, 0.0] });
    }

    #[test]
    fn bad_settings_are_refused_naming_the_setting() {
        let e = with(&["controller.k_c"]).unwrap_err();
        assert!(e.field == "--set controller.k_c" && e.message.contains("KEY=VALUE"), "{e}");
        let e = with(&["agents.9.delay=0.1"]).unwrap_err();
        assert!(e.message.contains("agents has 4 entries"), "{e}");
        let e = with(&["agents.x.delay=0.1"]).unwrap_err();
        assert!(e.message.contains("index it with a number"), "{e}");
        let e = with(&["dim.x=1"]).unwrap_err();
        assert!(e.message.contains("dim is of type integer"), "{e}");
        // Checked like the file: an unknown key, a bad value.
        let e = with(&["controller.k_cc=1"]).unwrap_err();
        assert!(
            e.file.contains("with --set") && e.field.starts_with("controller") && e.message.contains("k_cc"),
            "{e}"
        );
        let e = with(&["controller.k_c=-1"]).unwrap_err();
        assert_eq!(e.field, "controller.k_c", "{e}");
    }
}

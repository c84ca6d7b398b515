//! The run id: the one rule for what names a run.
//!
//! A run id is the second chunk of every Zenoh key of a run
//! (`formation/<run>/…`) and the name of its result directory. Scenario
//! validation ([`crate::scenario::Scenario::from_raw`]), the key builders of
//! `formation-runtime` and the CLI's `--run` all check it with [`RunId::new`],
//! so `formation check`, `sim` and `launch` accept exactly the same ids.

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use std::fmt;
use std::str::FromStr;

/// A validated run id.
///
/// Non-empty, only ASCII letters, digits, `_`, `.` and `-`, and not `.` or
/// `..` (run ids also name result directories). In particular it cannot start
/// with `@` (Zenoh's reserved chunks, which `**` does not cross) and cannot
/// contain `/`, `*`, `$`, `?` or `#`, so it is always exactly one literal chunk
/// of a key expression.
///
/// Serializes as its string; deserializing validates it.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct RunId(String);

/// Why a string is not a valid [`RunId`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RunIdError {
    /// The run id is the empty string.
    #[error("invalid run id \"\": a run id must not be empty")]
    EmptyRunId,
    /// The run id starts with `@`, which Zenoh reserves.
    #[error("invalid run id {run:?}: it must not start with '@' (Zenoh reserves '@' chunks)")]
    ReservedRunId {
        /// The rejected run id.
        run: String,
    },
    /// The run id contains a character outside `[A-Za-z0-9_.-]`.
    #[error("invalid run id {run:?}: character {ch:?} is not allowed (use only A-Z a-z 0-9 _ . -)")]
    InvalidRunIdChar {
        /// The rejected run id.
        run: String,
        /// The first offending character.
        ch: char,
    },
    /// The run id is `.` or `..`.
    #[error("invalid run id {run:?}: '.' and '..' are not run ids")]
    DotRunId {
        /// The rejected run id.
        run: String,
    },
}

impl RunId {
    /// Validates `run` as a run id.
    pub fn new(run: impl Into<String>) -> Result<Self, RunIdError> {
        let run = run.into();
        validate(&run)?;
        Ok(Self(run))
    }

    /// The run id as a string slice.
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

fn validate(run: &str) -> Result<(), RunIdError> {
    if run.is_empty() {
        return Err(RunIdError::EmptyRunId);
    }
    if run.starts_with('@') {
        return Err(RunIdError::ReservedRunId { run: run.into() });
    }
    if let Some(ch) = run.chars().find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '_' | '.' | '-'))) {
        return Err(RunIdError::InvalidRunIdChar { run: run.into(), ch });
    }
    if run == "." || run == ".." {
        return Err(RunIdError::DotRunId { run: run.into() });
    }
    Ok(())
}

impl fmt::Display for RunId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl FromStr for RunId {
    type Err = RunIdError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::new(s)
    }
}

impl AsRef<str> for RunId {
    fn as_ref(&self) -> &str {
        &self.0
    }
}

impl TryFrom<String> for RunId {
    type Error = RunIdError;

    fn try_from(s: String) -> Result<Self, Self::Error> {
        Self::new(s)
    }
}

impl TryFrom<&str> for RunId {
    type Error = RunIdError;

    fn try_from(s: &str) -> Result<Self, Self::Error> {
        Self::new(s)
    }
}

impl Serialize for RunId {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(&self.0)
    }
}

impl<'de> Deserialize<'de> for RunId {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let run = String::deserialize(deserializer)?;
        Self::new(run).map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rejects_bad_run_ids() {
        assert_eq!(RunId::new(""), Err(RunIdError::EmptyRunId));
        assert!(matches!(
            RunId::new("@admin"),
            Err(RunIdError::ReservedRunId { run }) if run == "@admin"
        ));
        for (bad, ch) in [
            ("a/b", '/'),
            ("a*", '*'),
            ("**", '*'),
            ("a$b", '$'),
            ("a?", '?'),
            ("a#b", '#'),
            ("a b", ' '),
            ("x@y", '@'),
            ("é", 'é'),
            ("tab\t", '\t'),
        ] {
            match RunId::new(bad) {
                Err(RunIdError::InvalidRunIdChar { run, ch: got }) => {
                    assert_eq!(run, bad);
                    assert_eq!(got, ch);
                }
                other => panic!("{bad:?}: {other:?}"),
            }
        }
        assert!(matches!(RunId::new("."), Err(RunIdError::DotRunId { .. })));
        assert!(matches!(RunId::new(".."), Err(RunIdError::DotRunId { .. })));
        for good in ["a", "run-1", "2025.01.02_x", "...", "-", "A_Z-0.9"] {
            assert_eq!(RunId::new(good).unwrap().as_str(), good);
        }
        // The error names the run id.
        let msg = RunId::new("my run").unwrap_err().to_string();
        assert!(msg.contains("\"my run\""), "{msg}");
        let msg = "@x".parse::<RunId>().unwrap_err().to_string();
        assert!(msg.contains("\"@x\""), "{msg}");
    }

    #[test]
    fn conversions_agree_with_new() {
        let r = RunId::new("run-1_a.b").unwrap();
        assert_eq!(r.to_string(), "run-1_a.b");
        assert_eq!(r.as_ref(), "run-1_a.b");
        assert_eq!("run-1_a.b".parse::<RunId>().unwrap(), r);
        assert_eq!(RunId::try_from("run-1_a.b").unwrap(), r);
        assert_eq!(RunId::try_from(String::from("run-1_a.b")).unwrap(), r);
        assert_eq!(RunId::try_from(".."), Err(RunIdError::DotRunId { run: "..".into() }));
        assert_eq!(RunId::try_from(String::new()), Err(RunIdError::EmptyRunId));
    }

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    struct Holder {
        run: RunId,
    }

    #[test]
    fn serde_is_a_validated_string() {
        let h = Holder { run: RunId::new("r7").unwrap() };
        let text = toml::to_string(&h).unwrap();
        assert_eq!(text.trim(), "run = \"r7\"");
        assert_eq!(toml::from_str::<Holder>(&text).unwrap(), h);
        for bad in ["..", "a/b", "@x", ""] {
            let e = toml::from_str::<Holder>(&format!("run = {bad:?}")).unwrap_err();
            let want = RunId::new(bad).unwrap_err().to_string();
            assert!(e.message().contains(&want), "{bad:?}: {e}");
        }
        assert!(toml::from_str::<Holder>("run = 7").is_err());
    }
}

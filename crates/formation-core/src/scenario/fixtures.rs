//! Fixtures shared by the scenario module's tests.

use super::{Scenario, ScenarioError};

pub(super) const PAPER: &str = include_str!("../../../../scenarios/paper-example2.toml");

/// The shipped paper scenario with the first `from` replaced by `to`.
pub(super) fn edit(from: &str, to: &str) -> String {
    assert!(PAPER.contains(from), "fixture text {from:?} not found");
    PAPER.replacen(from, to, 1)
}

/// The error `text` is rejected with (as `bad.toml`).
pub(super) fn error(text: &str) -> ScenarioError {
    Scenario::from_toml(text, "bad.toml").expect_err("scenario should be rejected")
}

/// `text` is rejected naming `field`, with a message containing `words`.
pub(super) fn assert_names(text: &str, field: &str, words: &str) {
    let e = error(text);
    assert_eq!(e.file, "bad.toml");
    assert_eq!(e.field, field, "{e}");
    assert!(e.message.contains(words), "message {:?} should say {words:?}", e.message);
    assert!(e.to_string().starts_with(&format!("bad.toml: {field}: ")));
}

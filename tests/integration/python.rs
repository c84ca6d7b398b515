//! The Python package (`crates/formation-py`, `import formation`): its
//! pytest suite (crates/formation-py/tests) against the installed package,
//! with this test run's `formation` binary as the CLI it is compared with.
//!
//! `.ci/run` installs the package (`pip install ./crates/formation-py`),
//! pytest and numpy, and sets `FORMATION_REQUIRE_PYTHON=1`, so there this
//! test fails, not skips, without them. Elsewhere it skips, loudly.

use crate::support::{self, Proc};
use std::process::Command;
use std::time::Duration;

/// The Python that has `formation`, pytest and numpy (`FORMATION_PYTHON`,
/// else `python3`), or `None` (skip) unless CI requires it.
fn python() -> Option<String> {
    let python = std::env::var("FORMATION_PYTHON").unwrap_or_else(|_| "python3".into());
    let probe = Command::new(&python).args(["-c", "import formation, pytest, numpy"]).output();
    let why = match &probe {
        Ok(o) if o.status.success() => return Some(python),
        Ok(o) => String::from_utf8_lossy(&o.stderr).trim().lines().last().unwrap_or("").to_string(),
        Err(e) => format!("{python}: {e}"),
    };
    assert!(
        std::env::var_os("FORMATION_REQUIRE_PYTHON").is_none(),
        "FORMATION_REQUIRE_PYTHON is set but `{python} -c 'import formation, pytest, numpy'` failed: {why} \
         (pip install maturin pytest numpy ./crates/formation-py)"
    );
    eprintln!("SKIPPED: the Python tests need the package, pytest and numpy ({why}; pip install ./crates/formation-py pytest)");
    None
}

#[test]
fn the_python_package_passes_its_tests_against_this_build() {
    let Some(python) = python() else { return };
    let root = support::workspace_root();
    let tests = root.join("crates/formation-py/tests");
    let bin = format!("FORMATION_BIN={}", support::bin());
    let args = [bin.as_str(), python.as_str(), "-m", "pytest", "-q", "-p", "no:cacheprovider", "-rs"];
    let pytest = Proc::spawn_program("env", args.iter().copied().chain([tests.to_str().expect("utf-8 path")]), &root);
    let out = pytest.finish(Duration::from_secs(600));
    eprintln!("{}", support::tail(&out.stdout, 8000));
    out.assert_success("pytest crates/formation-py/tests");
    // Every test ran: none skipped (a skip here would hide a missing piece).
    let last = out.stdout.lines().rev().find(|l| l.contains(" passed")).unwrap_or("");
    assert!(!last.contains("skipped"), "some Python tests skipped: {last}");
}

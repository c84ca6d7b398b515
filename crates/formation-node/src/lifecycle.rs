//! A child of `formation launch`: it watches its launcher (its stdin, a
//! pipe from the launcher) and leaves when the launcher does.

use std::io::Read;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Set once this child's launcher went away (its stdin pipe closed).
static LAUNCHER_GONE: AtomicBool = AtomicBool::new(false);
/// This process watches its launcher ([`exit_with_parent`]).
static WATCHING: AtomicBool = AtomicBool::new(false);

/// This process is a child of a launcher that went away (so the others
/// leaving is the launcher's death, not theirs). The siblings see the same
/// pipe close at the same moment and may leave first, so a failure asks this
/// with a short grace: up to `within` for the news to arrive.
pub fn launcher_gone(within: Duration) -> bool {
    if !WATCHING.load(Ordering::SeqCst) {
        return false;
    }
    let deadline = Instant::now() + within;
    loop {
        if LAUNCHER_GONE.load(Ordering::SeqCst) {
            return true;
        }
        if Instant::now() >= deadline {
            return false;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// For children of a launch: exit once stdin (a pipe from the launcher) closes,
/// after `grace`. The plant gets a grace period so that it can notice the other
/// processes leaving, flush every complete row and write its summary first.
pub fn exit_with_parent(grace: Duration) {
    WATCHING.store(true, Ordering::SeqCst);
    std::thread::spawn(move || {
        let mut sink = [0u8; 64];
        let mut stdin = std::io::stdin();
        loop {
            match stdin.read(&mut sink) {
                Ok(0) | Err(_) => {
                    LAUNCHER_GONE.store(true, Ordering::SeqCst);
                    tracing::error!("the launcher went away; exiting in {grace:?}");
                    std::thread::sleep(grace);
                    std::process::exit(70);
                }
                Ok(_) => {}
            }
        }
    });
}

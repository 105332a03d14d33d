//! The binary's output into a pipe its reader closed (`seam config show | head -1`): the
//! command ends quietly with success instead of panicking on the broken pipe.
#![allow(clippy::unwrap_used)]

use std::io::Read as _;
use std::process::{Command, Stdio};

fn closed_early(args: &[&str]) -> (bool, String) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_seam"))
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Close the pipe before the command writes: its output hits a closed reader.
    drop(child.stdout.take());
    let mut err = String::new();
    child
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut err)
        .unwrap();
    (child.wait().unwrap().success(), err)
}

#[test]
fn a_closed_pipe_ends_the_output_quietly() {
    for args in [
        &["config", "show"][..],
        &["config", "show", "--json"][..],
        &["sim", "--method", "all", "--seconds", "1"][..],
    ] {
        let (ok, err) = closed_early(args);
        assert!(ok, "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
    }
}

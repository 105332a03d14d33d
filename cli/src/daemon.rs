//! The daemon: `seam run`, the controller in a real-time loop on SocketCAN or the in-process simulated drives, fed over UDP or serial.

/// Arguments of `seam run`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `seam run`.
///
/// # Errors
/// A message for the user.
pub fn main(_args: Args) -> Result<(), String> {
    Err("seam run: not built yet".to_string())
}

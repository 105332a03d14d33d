//! Simulated CiA 402 drives served on a real CAN interface: `seam drives`.

/// Arguments of `seam drives`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `seam drives`.
///
/// # Errors
/// A message for the user.
pub fn main(_args: Args) -> Result<(), String> {
    Err("seam drives: not built yet".to_string())
}

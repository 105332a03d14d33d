//! Closed-loop evaluation of the six methods on simulated tasks: `seam eval`.

/// Arguments of `seam eval`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `seam eval`.
///
/// # Errors
/// A message for the user.
pub fn main(_args: Args) -> Result<(), String> {
    Err("seam eval: not built yet".to_string())
}

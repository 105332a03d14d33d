//! The policy server: `seam serve`, the reference model answering a controller over the link.

/// Arguments of `seam serve`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `seam serve`.
///
/// # Errors
/// A message for the user.
pub fn main(_args: Args) -> Result<(), String> {
    Err("seam serve: not built yet".to_string())
}

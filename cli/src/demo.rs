//! The demonstration: `seam demo`, the default robot, one task, all six methods.

/// Arguments of `seam demo`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `seam demo`.
///
/// # Errors
/// A message for the user.
pub fn main(_args: Args) -> Result<(), String> {
    Err("seam demo: not built yet".to_string())
}

//! Offline inter-chunk error analysis: `seam analyze`.

/// Arguments of `seam analyze`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `seam analyze`.
///
/// # Errors
/// A message for the user.
pub fn main(_args: Args) -> Result<(), String> {
    Err("seam analyze: not built yet".to_string())
}

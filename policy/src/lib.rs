#![doc = include_str!("../README.md")]

pub mod analysis;
pub mod chunk;
pub mod delay;
pub mod denoiser;
pub mod divergence;
pub mod mixture;
pub mod model;
pub mod noise;
pub mod sampler;
pub mod server;
pub mod task;
pub mod weights;

pub use chunk::{Chunk, ChunkRequest, DenoiseMethod, RequestError, DEFAULT_BETA};
pub use delay::{Delay, DelayConfig, DelayConfigError, DelayModel, LatencyShape};
pub use denoiser::{DenoiseError, Denoiser};
pub use divergence::Divergence;
pub use mixture::{GaussianComponent, MixtureError, TrajectoryMixture};
pub use model::{ConfigError, DofGroup, ModeConfig, ModelConfig, ReferencePolicy, RespondError};
pub use sampler::{guidance_weight, integrate, sample, Guidance, Prior, SampleError};
pub use task::{Body, TaskError, TaskKind, TaskOptions, TaskPolicy, TaskScore, TaskWorld};
pub use weights::{weights, Schedule};

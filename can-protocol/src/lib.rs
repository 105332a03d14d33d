#![cfg_attr(not(any(test, feature = "std")), no_std)]
#![doc = include_str!("../README.md")]

pub mod busload;
pub mod cia402;
pub mod commission;
pub mod emcy;
pub mod id;
pub mod message;
pub mod mit;
pub mod nmt;
pub mod object;
pub mod pdo;
pub mod sdo;
pub mod sync;
pub mod units;
pub mod wire;

pub use busload::{BusConfig, BusLoad, BusLoadError, BusName, CycleFrames, DEFAULT_MAX_LOAD};
pub use cia402::{
    disable_command, next_command, quick_stop, Controlword, PowerState, Statusword,
    UnknownStatusword,
};
pub use commission::{abort_text, accepting_answer, LayoutError, MapEntry, PdoLayout, PdoMapping};
pub use emcy::Emcy;
pub use id::{ClassifyError, CobId, Function, NodeId};
pub use message::{Direction, Message};
pub use mit::{
    DamiaoCommand, DamiaoState, MitCommand, MitDecodeError, MitField, MitModel, MitPackError,
    MitRanges, MitReply,
};
pub use nmt::{Heartbeat, Nmt, NmtCommand, NmtState};
pub use pdo::{Rpdo1, Tpdo1, Tpdo2};
pub use sdo::{SdoData, SdoRequest, SdoRequestOp, SdoResponse, SdoResponseOp};
pub use sync::{SyncCounter, SyncFrame};
pub use units::{JointScale, RangeError, ScaleError};
pub use wire::ParseError;

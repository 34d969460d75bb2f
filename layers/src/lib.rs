//! `layers`: modules (convolutions, batch norm and their blocks), named
//! parameters and their initialisation, Adam, learning-rate schedules, and
//! the weight formats (native checkpoints, safetensors, npy).

#![forbid(unsafe_code)]

pub mod adam;
pub mod checkpoint;
pub mod error;
pub mod init;
pub mod modules;
pub mod npy;
pub mod params;
pub mod safetensors;
pub mod schedule;
pub mod torch;

pub use adam::{Adam, AdamConfig, AdamSlot};
pub use checkpoint::{
    fnv1a64, read_file, stored_checksum, write_atomic, Checkpoint, Resume,
    CHECKPOINT_FORMAT_VERSION,
};
pub use error::{LayersError, Result, StateMismatch, TensorMismatch};
pub use init::Init;
pub use params::{Array, ArrayData, Entry, Grads, IntTensor, Kind, ParamId, Params, Value};
pub use schedule::{Decay, LrSchedule};

//! Real inputs from other tools: COLMAP sparse models ([`colmap`]),
//! Middlebury `*_par.txt` camera files ([`middlebury`]) — both written out as
//! the MVSNet test layout by [`scene`] — and PyTorch checkpoints of the
//! official model ([`torch`], through a stored-zip reader [`zip`] and an
//! allowlist unpickler [`pickle`]), which live with the other weight formats
//! in `layers::torch` and are re-exported here.

pub mod colmap;
pub mod middlebury;
pub mod scene;
pub use layers::torch;
pub use layers::torch::{pickle, zip};

//! Native checkpoints: model parameters and buffers, optimiser state and
//! training progress in one bincode (v1) file, written atomically.
//!
//! File layout: the 8-byte magic `LAMVSCKP`, then the bincode encoding
//! (fixed-width little-endian integers) of a record holding the format
//! version, a model-configuration tag (e.g. `"lamvsnet-late-ntrain5"`), the
//! epoch and global step, every [`Params`] entry (name, kind, requires_grad,
//! shape, data in the model's precision) in state_dict order, and the Adam
//! hyper-parameters and per-parameter moments, and (format 2) an optional
//! opaque trainer-state text (the trainer's data order, RNG counters and
//! settings, as JSON written by `mvs::train`), and (format 3) a trailer: the
//! 8-byte little-endian FNV-1a-64 of every byte before it, so a flipped or
//! lost byte anywhere is refused on load ([`stored_checksum`]) instead of
//! decoding into different weights. The learning-rate schedule is a pure
//! function of the step ([`crate::schedule`]), so the step restores it.
//! Format 1 and 2 files (no trainer state / no checksum) still load.
//!
//! Saving and loading round-trip bit-exactly. Loading checks the magic, the
//! version and the tag, and then loads strictly: missing, unexpected or
//! mis-shaped tensors fail with every one of them named.
//!
//! PyTorch equivalent: `torch.save({"model": model.state_dict(),
//! "optimizer": optimizer.state_dict(), "epoch": e}, path)` and
//! `model.load_state_dict(ckpt["model"], strict=True)`.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

use bincode::Options;
use serde::{Deserialize, Serialize};
use tensor::Element;

use crate::adam::{Adam, AdamConfig, AdamSlot};
use crate::error::{LayersError, Result, MEMORY};
use crate::params::{checked_numel, Array, Kind, Params};

/// Written into every checkpoint; a file with another version is refused.
pub const CHECKPOINT_FORMAT_VERSION: u32 = 3;

/// FNV-1a, 64 bit: a stable fingerprint of bytes (not a cryptographic
/// hash; a corruption check and a cache key). The checkpoint trailer and
/// `mvs`'s settings keys and model digests.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Length of the format-3 checksum trailer.
const CHECKSUM_BYTES: usize = 8;

/// The checksum a checkpoint file carries, verified against its bytes:
/// `Some(sum)` for a format-3 file whose trailer matches, `None` for a
/// format 1 or 2 file (written before checksums), an error naming both
/// values when they differ (the file is corrupt or was edited).
pub fn stored_checksum(bytes: &[u8]) -> Result<Option<u64>> {
    if bytes.len() < MAGIC.len() + 4 || &bytes[..MAGIC.len()] != MAGIC {
        return Ok(None);
    }
    // invariant: a slice of fixed length.
    let version = u32::from_le_bytes(bytes[MAGIC.len()..MAGIC.len() + 4].try_into().expect("4"));
    if version < 3 {
        return Ok(None);
    }
    if bytes.len() < MAGIC.len() + 4 + CHECKSUM_BYTES {
        return Err(err("truncated: the checksum trailer is cut off"));
    }
    let (content, trailer) = bytes.split_at(bytes.len() - CHECKSUM_BYTES);
    // invariant: split_at leaves exactly CHECKSUM_BYTES.
    let stored = u64::from_le_bytes(trailer.try_into().expect("8 bytes"));
    let actual = fnv1a64(content);
    if stored != actual {
        return Err(err(format!(
            "checksum mismatch: the trailer says FNV-1a-64 {stored:016x}, the {} bytes before \
             it give {actual:016x} (the file is corrupt, truncated or was edited)",
            content.len()
        )));
    }
    Ok(Some(stored))
}

const MAGIC: &[u8; 8] = b"LAMVSCKP";

#[derive(Serialize, Deserialize)]
struct EntryRecord {
    name: String,
    buffer: bool,
    requires_grad: bool,
    array: Array,
}

#[derive(Serialize, Deserialize)]
struct SlotRecord {
    name: String,
    step: u64,
    exp_avg: Array,
    exp_avg_sq: Array,
}

#[derive(Serialize, Deserialize)]
struct AdamRecord {
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    weight_decay: f64,
    slots: Vec<SlotRecord>,
}

#[derive(Serialize, Deserialize)]
struct Record {
    format_version: u32,
    model_config: String,
    epoch: u64,
    step: u64,
    entries: Vec<EntryRecord>,
    optimizer: Option<AdamRecord>,
    trainer_state: Option<String>,
}

/// Format 1: [`Record`] without the trainer state.
#[derive(Deserialize)]
struct RecordV1 {
    format_version: u32,
    model_config: String,
    epoch: u64,
    step: u64,
    entries: Vec<EntryRecord>,
    optimizer: Option<AdamRecord>,
}

/// Everything needed to resume training or run inference.
#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint<T: Element = f32> {
    /// Identifies the model variant (architecture, number of training views);
    /// loading into a model with another tag is refused.
    pub model_config: String,
    /// The last completed epoch.
    pub epoch: u64,
    /// Global optimiser steps taken so far.
    pub step: u64,
    /// Model parameters and buffers.
    pub params: Params<T>,
    /// Optimiser state (`None` for an inference-only checkpoint).
    pub optimizer: Option<Adam<T>>,
    /// Opaque state of the training loop that wrote the file (`None` in
    /// format-1 files and inference-only checkpoints).
    pub trainer_state: Option<String>,
}

/// What [`Checkpoint::restore`] hands back besides the loaded parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct Resume<T: Element = f32> {
    pub epoch: u64,
    pub step: u64,
    pub optimizer: Option<Adam<T>>,
}

fn codec() -> impl Options {
    bincode::DefaultOptions::new()
        .with_fixint_encoding()
        .with_little_endian()
}

fn err(message: impl Into<String>) -> LayersError {
    LayersError::format(Path::new(MEMORY), "checkpoint", message)
}

impl<T: Element> Checkpoint<T> {
    /// The file bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let entries = self
            .params
            .iter()
            .map(|(name, e)| EntryRecord {
                name: name.to_string(),
                buffer: e.kind() == Kind::Buffer,
                requires_grad: e.requires_grad(),
                array: e.value().to_array(),
            })
            .collect();
        let optimizer = self.optimizer.as_ref().map(|adam| {
            let c = adam.config();
            // Slots by name, sorted by name: the order of the files written
            // before the optimiser was indexed by id.
            let mut named: Vec<(&str, &AdamSlot<T>)> = adam.slots_named(&self.params).collect();
            named.sort_unstable_by(|a, b| a.0.cmp(b.0));
            AdamRecord {
                lr: c.lr,
                beta1: c.beta1,
                beta2: c.beta2,
                eps: c.eps,
                weight_decay: c.weight_decay,
                slots: named
                    .into_iter()
                    .map(|(name, s)| SlotRecord {
                        name: name.to_string(),
                        step: s.step,
                        exp_avg: Array::from_tensor(&s.exp_avg),
                        exp_avg_sq: Array::from_tensor(&s.exp_avg_sq),
                    })
                    .collect(),
            }
        });
        let record = Record {
            format_version: CHECKPOINT_FORMAT_VERSION,
            model_config: self.model_config.clone(),
            epoch: self.epoch,
            step: self.step,
            entries,
            optimizer,
            trainer_state: self.trainer_state.clone(),
        };
        let mut out = MAGIC.to_vec();
        codec()
            .serialize_into(&mut out, &record)
            .map_err(|e| err(format!("cannot encode: {e}")))?;
        let sum = fnv1a64(&out);
        out.extend_from_slice(&sum.to_le_bytes());
        Ok(out)
    }

    /// Decodes file bytes (errors name `<memory>`; [`Checkpoint::load`]
    /// names the path).
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
            return Err(err(
                "expected the magic bytes LAMVSCKP (not a lamvs checkpoint)",
            ));
        }
        let mut body = &bytes[MAGIC.len()..];
        // The version is the first field: check it before decoding the rest,
        // so an older layout gets a version error, not a decoding error.
        if body.len() < 4 {
            return Err(err("truncated: the format version is cut off"));
        }
        // invariant: a slice of fixed length.
        let version = u32::from_le_bytes(body[..4].try_into().expect("4 bytes"));
        if !(1..=CHECKPOINT_FORMAT_VERSION).contains(&version) {
            return Err(LayersError::Incompatible {
                path: MEMORY.into(),
                what: "the checkpoint format version",
                expected: CHECKPOINT_FORMAT_VERSION.to_string(),
                found: version.to_string(),
            });
        }
        if stored_checksum(bytes)?.is_some() {
            body = &body[..body.len() - CHECKSUM_BYTES];
        }
        let decode_error = |e: bincode::Error| {
            // bincode's own text for a short read is "io error: " with nothing after it
            let why = match *e {
                bincode::ErrorKind::Io(ref io)
                    if io.kind() == std::io::ErrorKind::UnexpectedEof =>
                {
                    "the record ends before its last field (truncated)".to_string()
                }
                bincode::ErrorKind::SizeLimit => {
                    "a length field claims more bytes than the file holds".to_string()
                }
                ref other => other.to_string(),
            };
            err(format!("cannot decode: {why}"))
        };
        let record: Record = if version == 1 {
            let r: RecordV1 = codec()
                .with_limit(body.len() as u64)
                .deserialize(body)
                .map_err(decode_error)?;
            Record {
                format_version: r.format_version,
                model_config: r.model_config,
                epoch: r.epoch,
                step: r.step,
                entries: r.entries,
                optimizer: r.optimizer,
                trainer_state: None,
            }
        } else {
            codec()
                .with_limit(body.len() as u64)
                .deserialize(body)
                .map_err(decode_error)?
        };

        let mut params = Params::new();
        for e in record.entries {
            if checked_numel(&e.array.shape) != Some(e.array.len()) {
                return Err(err(format!(
                    "tensor {:?}: shape {:?} and {} data elements disagree",
                    e.name,
                    e.array.shape,
                    e.array.len()
                )));
            }
            if e.array.is_int() {
                params.add_int_buffer(&e.name, e.array.to_int()?)?;
            } else {
                let t = e.array.to_tensor::<T>().map_err(|_| {
                    err(format!(
                        "tensor {:?}: unsupported dtype {}",
                        e.name,
                        e.array.dtype()
                    ))
                })?;
                if e.buffer {
                    params.add_buffer(&e.name, t)?;
                } else {
                    params.add_parameter(&e.name, t)?;
                    params.set_requires_grad(&e.name, e.requires_grad)?;
                }
            }
        }

        let optimizer = match record.optimizer {
            None => None,
            Some(r) => {
                let config = AdamConfig {
                    lr: r.lr,
                    beta1: r.beta1,
                    beta2: r.beta2,
                    eps: r.eps,
                    weight_decay: r.weight_decay,
                };
                let mut state = BTreeMap::new();
                for s in r.slots {
                    let shape_fits = |a: &Array| checked_numel(&a.shape) == Some(a.len());
                    if !shape_fits(&s.exp_avg) || !shape_fits(&s.exp_avg_sq) {
                        return Err(err(format!(
                            "optimizer state {:?}: shape and data length disagree",
                            s.name
                        )));
                    }
                    let moment = |a: &Array| {
                        a.to_tensor::<T>().map_err(|_| {
                            err(format!("optimizer state {:?}: not float data", s.name))
                        })
                    };
                    let slot = AdamSlot {
                        step: s.step,
                        exp_avg: moment(&s.exp_avg)?,
                        exp_avg_sq: moment(&s.exp_avg_sq)?,
                    };
                    if state.insert(s.name.clone(), slot).is_some() {
                        return Err(err(format!("optimizer state {:?} appears twice", s.name)));
                    }
                }
                Some(Adam::from_parts(config, &params, state)?)
            }
        };
        Ok(Checkpoint {
            model_config: record.model_config,
            epoch: record.epoch,
            step: record.step,
            params,
            optimizer,
            trainer_state: record.trainer_state,
        })
    }

    /// Writes the checkpoint atomically: a crash leaves either the old file
    /// or the complete new one.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        write_atomic(path.as_ref(), &self.to_bytes()?)
    }

    /// Reads a checkpoint file.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes =
            read_file(path).map_err(|e| LayersError::io(path, "reading a checkpoint", e))?;
        Self::from_bytes(&bytes).map_err(|e| relabel(e, path))
    }

    /// Puts this checkpoint into a model: checks the configuration tag,
    /// loads the parameters strictly into `params` (which must already have
    /// the model's entries) and checks the optimiser state against them.
    /// On error `params` is unchanged.
    pub fn restore(self, expected_model_config: &str, params: &mut Params<T>) -> Result<Resume<T>> {
        if self.model_config != expected_model_config {
            return Err(LayersError::Incompatible {
                path: MEMORY.into(),
                what: "the model configuration",
                expected: expected_model_config.into(),
                found: self.model_config,
            });
        }
        let mut loaded = params.clone();
        loaded.load_from(&self.params)?;
        for (name, entry) in self.params.iter() {
            if entry.kind() == Kind::Parameter {
                loaded.set_requires_grad(name, entry.requires_grad())?;
            }
        }
        // The optimiser's ids are the checkpoint's; map them to the model's
        // by name (the same ids when both follow the same state_dict order).
        let optimizer = match &self.optimizer {
            Some(adam) => Some(adam.remap(&self.params, &loaded)?),
            None => None,
        };
        *params = loaded;
        Ok(Resume {
            epoch: self.epoch,
            step: self.step,
            optimizer,
        })
    }

    /// [`Checkpoint::load`] then [`Checkpoint::restore`], with the file
    /// named in every error.
    pub fn load_into(
        path: impl AsRef<Path>,
        expected_model_config: &str,
        params: &mut Params<T>,
    ) -> Result<Resume<T>> {
        let path = path.as_ref();
        Self::load(path)?
            .restore(expected_model_config, params)
            .map_err(|e| relabel(e, path))
    }
}

fn relabel(e: LayersError, path: &Path) -> LayersError {
    match e {
        LayersError::Incompatible {
            path: p,
            what,
            expected,
            found,
        } if p.as_os_str() == MEMORY => LayersError::Incompatible {
            path: path.to_path_buf(),
            what,
            expected,
            found,
        },
        other => other.at_path(path),
    }
}

/// Reads a whole file with a fallible allocation: a file larger than this
/// process can allocate (a sparse file, a `ulimit -v` below its size) is an
/// `OutOfMemory` I/O error instead of an abort in the allocator. Every file
/// lamvs reads whole goes through here (`mvs::io::read_bytes` wraps it).
pub fn read_file(path: &Path) -> std::io::Result<Vec<u8>> {
    use std::io::Read;
    let mut file = std::fs::File::open(path)?;
    let len = file.metadata()?.len();
    let mut bytes = Vec::new();
    usize::try_from(len)
        .ok()
        .and_then(|n| bytes.try_reserve_exact(n).ok())
        .ok_or_else(|| {
            std::io::Error::new(
                std::io::ErrorKind::OutOfMemory,
                format!("the file holds {len} bytes, more than this process can allocate"),
            )
        })?;
    file.read_to_end(&mut bytes)?;
    Ok(bytes)
}

/// Writes `bytes` to `path` atomically: creates the parent folder if needed,
/// writes `.<name>.<pid>-<n>.tmp` beside the target, flushes it to disk and
/// renames it over `path`, so readers never see a half-written file and an
/// interrupted write leaves the old file intact. The counter keeps two
/// threads writing the same name apart. Every file lamvs writes goes through
/// here (`mvs::io::write_atomic` wraps it).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let file_name = path
        .file_name()
        .ok_or_else(|| LayersError::InvalidArgument {
            op: "write",
            message: format!("{} does not name a file", path.display()),
        })?
        .to_string_lossy();
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| LayersError::io(dir, "creating the folder", e))?;
    }
    let tmp = path.with_file_name(format!(
        ".{file_name}.{}-{}.tmp",
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    let written = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()
    })()
    .map_err(|e| LayersError::io(&tmp, "writing the temporary file", e));
    let result = written.and_then(|()| {
        std::fs::rename(&tmp, path).map_err(|e| LayersError::io(path, "renaming into place", e))
    });
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::init::{add_batch_norm, Init};
    use crate::params::{ArrayData, Grads};

    fn model() -> Params<f32> {
        let mut p = Params::new();
        let mut init = Init::new(3);
        init.add_conv(&mut p, "a.conv", &[4, 2, 3, 3], false, false)
            .unwrap();
        add_batch_norm(&mut p, "a.bn", 4).unwrap();
        init.add_conv(&mut p, "head", &[1, 4, 1, 1], false, true)
            .unwrap();
        p
    }

    fn trained() -> Checkpoint<f32> {
        let mut params = model();
        let mut adam = Adam::new(AdamConfig::default()).unwrap();
        let grads: Grads<f32> = params
            .trainable_ids()
            .map(|(id, _, t)| (id, t.map(|v| v * 0.5 + 0.01)))
            .collect();
        adam.step(&mut params, &grads).unwrap();
        params
            .increment_counter("a.bn.num_batches_tracked")
            .unwrap();
        params.set_requires_grad("head.bias", false).unwrap();
        Checkpoint {
            model_config: "test-model".into(),
            epoch: 3,
            step: 77,
            params,
            optimizer: Some(adam),
            trainer_state: Some("{\"epoch\": 3}".into()),
        }
    }

    #[test]
    fn format_1_and_2_files_still_load() {
        // A format-2 file is the format-3 file without its checksum
        // trailer; a format-1 record is the format-2 record without its last
        // field (an `Option`, encoded as one tag byte 0 when `None`).
        let mut ckpt = trained();
        let mut v2 = ckpt.to_bytes().unwrap();
        v2.truncate(v2.len() - CHECKSUM_BYTES);
        v2[8..12].copy_from_slice(&2u32.to_le_bytes());
        assert_eq!(stored_checksum(&v2).unwrap(), None);
        assert_eq!(Checkpoint::<f32>::from_bytes(&v2).unwrap(), ckpt);
        ckpt.trainer_state = None;
        let mut bytes = ckpt.to_bytes().unwrap();
        bytes.truncate(bytes.len() - CHECKSUM_BYTES);
        assert_eq!(bytes.pop(), Some(0));
        bytes[8..12].copy_from_slice(&1u32.to_le_bytes());
        assert_eq!(Checkpoint::<f32>::from_bytes(&bytes).unwrap(), ckpt);
    }

    #[test]
    fn a_truncated_format_2_file_says_so() {
        // Format 2 has no trailer to catch the cut: the decoder must name it
        // (bincode's own text for a short read is "io error: " alone).
        let mut v2 = trained().to_bytes().unwrap();
        v2.truncate(v2.len() - CHECKSUM_BYTES);
        v2[8..12].copy_from_slice(&2u32.to_le_bytes());
        for len in [13, v2.len() / 2, v2.len() - 1] {
            let e = Checkpoint::<f32>::from_bytes(&v2[..len])
                .unwrap_err()
                .to_string();
            assert!(
                (e.contains("(truncated)") || e.contains("claims more bytes than the file holds"))
                    && !e.contains("io error"),
                "cut to {len} bytes: {e}"
            );
        }
    }

    #[test]
    fn the_checksum_refuses_any_changed_byte() {
        let bytes = trained().to_bytes().unwrap();
        let sum = stored_checksum(&bytes).unwrap().unwrap();
        assert_eq!(sum, fnv1a64(&bytes[..bytes.len() - CHECKSUM_BYTES]));
        // A flipped bit in a weight decodes fine without the trailer: the
        // checksum is what catches it.
        for at in [
            12,
            bytes.len() / 2,
            bytes.len() - CHECKSUM_BYTES - 1,
            bytes.len() - 1,
        ] {
            let mut bad = bytes.clone();
            bad[at] ^= 0x10;
            let e = Checkpoint::<f32>::from_bytes(&bad).unwrap_err().to_string();
            assert!(e.contains("checksum mismatch"), "byte {at}: {e}");
        }
        assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
    }

    #[test]
    fn bytes_round_trip_bit_exactly() {
        let ckpt = trained();
        let bytes = ckpt.to_bytes().unwrap();
        let back = Checkpoint::<f32>::from_bytes(&bytes).unwrap();
        assert_eq!(back, ckpt);
        assert_eq!(back.to_bytes().unwrap(), bytes);
        for ((_, a), (_, b)) in back.params.to_arrays().iter().zip(ckpt.params.to_arrays()) {
            if let (ArrayData::F32(x), ArrayData::F32(y)) = (&a.data, &b.data) {
                assert!(x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits()));
            }
        }
    }

    #[test]
    fn restore_checks_tag_and_loads_state() {
        let ckpt = trained();
        let mut fresh = model();
        let err = ckpt.clone().restore("other", &mut fresh).unwrap_err();
        assert!(err.to_string().contains("model configuration"), "{err}");
        assert_eq!(fresh, model());
        let resume = ckpt.clone().restore("test-model", &mut fresh).unwrap();
        assert_eq!(fresh, ckpt.params);
        assert_eq!((resume.epoch, resume.step), (3, 77));
        assert_eq!(resume.optimizer, ckpt.optimizer);
    }

    #[test]
    fn corrupt_bytes_fail_cleanly() {
        let bytes = trained().to_bytes().unwrap();
        for cut in [0, 5, 8, 11, 12, 40, bytes.len() / 2, bytes.len() - 1] {
            assert!(
                Checkpoint::<f32>::from_bytes(&bytes[..cut]).is_err(),
                "cut {cut}"
            );
        }
        let mut other_version = bytes.clone();
        other_version[8] = 9;
        let e = Checkpoint::<f32>::from_bytes(&other_version).unwrap_err();
        assert!(e.to_string().contains("format version"), "{e}");
        let mut trailing = bytes;
        trailing.push(0);
        assert!(Checkpoint::<f32>::from_bytes(&trailing).is_err());
    }

    #[test]
    fn f64_checkpoint_round_trips_too() {
        let ckpt = trained();
        let wide = Checkpoint::<f64> {
            model_config: ckpt.model_config.clone(),
            epoch: 0,
            step: 0,
            params: ckpt.params.cast::<f64>(),
            optimizer: None,
            trainer_state: None,
        };
        let back = Checkpoint::<f64>::from_bytes(&wide.to_bytes().unwrap()).unwrap();
        assert_eq!(back, wide);
    }
}

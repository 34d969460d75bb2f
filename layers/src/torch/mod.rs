//! PyTorch checkpoints as `torch.save` writes them (PyTorch ≥ 1.6), read
//! without Python and without executing anything.
//!
//! The file is a zip archive of stored entries ([`zip`]) under one
//! folder `<name>/`:
//!
//! ```text
//! <name>/data.pkl        pickle (protocol 2) of the saved object; tensors are
//!                        _rebuild_tensor_v2(storage, offset, size, stride, …),
//!                        storages persistent ids ('storage', torch.FloatStorage, key, 'cpu', numel)
//! <name>/data/<key>      raw storage bytes, little-endian (see <name>/byteorder)
//! <name>/byteorder, version, .format_version, .storage_alignment, .data/serialization_id
//! ```
//!
//! The pickle is interpreted by the bounded allowlist unpickler of
//! [`pickle`]: any global other than the few a state_dict needs is
//! refused with its name. The official LAMVSNet checkpoints are
//! `{'epoch', 'model': state_dict, 'optimizer', 'lr_scheduler'}` (SPEC §15);
//! the state_dict is taken from the `model` key (or `state_dict`, or the
//! object itself when it is a dict of tensors), and the `module.` prefix that
//! `nn.DataParallel` / `DistributedDataParallel` put on every key is
//! stripped. Loading into the network is then the strict safetensors rule
//! ([`crate::Params::load_arrays`]): every name, shape and kind must match.

pub mod pickle;
pub mod zip;

use crate::error::{LayersError, Result};
use crate::params::{Array, ArrayData};
use crate::safetensors::{bf16_to_f32, f16_to_f32};
use pickle::{unpickle, Object, StorageDtype, TensorRef, Value};
use std::path::Path;
use zip::ZipArchive;

/// The state_dict of a checkpoint and what was found around it.
#[derive(Debug, Clone, PartialEq)]
pub struct TorchCheckpoint {
    /// Tensors in pickle order, names without the `module.` prefix.
    pub tensors: Vec<(String, Array)>,
    /// The top-level key the state_dict came from (`"model"`, `"state_dict"`),
    /// or `None` when the saved object was the state_dict itself.
    pub state_key: Option<String>,
    /// How many names had the `module.` prefix removed.
    pub prefix_stripped: usize,
    /// The top-level `epoch` entry, if it is an int.
    pub epoch: Option<i64>,
    /// The string keys of the saved top-level dict (e.g. `epoch, model, optimizer, lr_scheduler`).
    pub top_level_keys: Vec<String>,
}

/// The prefix distributed / data-parallel training puts on every name.
pub const DATA_PARALLEL_PREFIX: &str = "module.";

/// Reads the state_dict of a `torch.save` checkpoint.
pub fn read_checkpoint(path: &Path) -> Result<TorchCheckpoint> {
    let bytes = crate::read_file(path).map_err(|e| LayersError::io(path, "reading", e))?;
    if bytes.first() == Some(&0x80) {
        return Err(LayersError::parse(
            path,
            "byte 0",
            "this is the legacy (pre-1.6, non-zip) torch.save format, which is not read; \
             re-save it with `torch.save(torch.load(path, weights_only=True), path)` in PyTorch >= 1.6",
        ));
    }
    let zip = ZipArchive::open(path)?;
    // The pickle is `<name>/data.pkl`, one folder deep.
    let pkls: Vec<&str> = zip
        .entries()
        .iter()
        .map(|e| e.name.as_str())
        .filter(|n| n.ends_with("/data.pkl") && n.matches('/').count() == 1)
        .collect();
    let pkl = match pkls.as_slice() {
        [one] => *one,
        [] => {
            return Err(LayersError::parse(
                path,
                "zip directory",
                "no `<name>/data.pkl` entry: not a torch.save checkpoint",
            ))
        }
        more => {
            return Err(LayersError::parse(
                path,
                "zip directory",
                format!(
                    "{} `data.pkl` entries ({}); expected one",
                    more.len(),
                    more.join(", ")
                ),
            ))
        }
    };
    let prefix = &pkl[..pkl.len() - "data.pkl".len()];
    if let Some(e) = zip.entry(&format!("{prefix}byteorder")) {
        let order = zip.data(e)?;
        if order != b"little" {
            return Err(LayersError::parse(
                path,
                format!("entry {}", e.name),
                format!(
                    "storages are `{}`-endian; only little-endian checkpoints are read",
                    String::from_utf8_lossy(order)
                ),
            ));
        }
    }
    // invariant: the entry was found in the listing above.
    let pickle = unpickle(path, pkl, zip.data(zip.entry(pkl).expect("listed above"))?)?;
    let root = pickle.root;
    let top: Vec<(String, Value)> = pickle
        .dict(root)
        .ok_or_else(|| {
            LayersError::parse(
                path,
                pkl,
                format!(
                    "the saved object is a {}, expected a dict (a state_dict or a checkpoint dict)",
                    pickle.type_name(root)
                ),
            )
        })?
        .iter()
        .filter_map(|(k, v)| pickle.str(*k).map(|s| (s.to_string(), *v)))
        .collect();
    let top_level_keys: Vec<String> = top.iter().map(|(k, _)| k.clone()).collect();
    let epoch = top
        .iter()
        .find(|(k, _)| k == "epoch")
        .and_then(|(_, v)| match v {
            Value::Int(e) => Some(*e),
            _ => None,
        });
    let (state_key, state) = match ["model", "state_dict"]
        .iter()
        .find_map(|k| top.iter().find(|(name, _)| name == k))
    {
        Some((k, v)) => (Some(k.clone()), *v),
        None => (None, root),
    };
    let items = pickle.dict(state).ok_or_else(|| {
        LayersError::parse(
            path,
            pkl,
            format!(
                "`{}` is a {}, expected a state_dict (a dict of tensors)",
                state_key.as_deref().unwrap_or("the saved object"),
                pickle.type_name(state)
            ),
        )
    })?;
    let file_len = zip_len(&zip);
    // The elements all views gather, together: honest files view each
    // stored element about once (tied weights: a few times), while views
    // with stride 0 or shared storages could otherwise make a 44 KB file
    // gather 1.5 GB. 4 elements per byte of the archive, plus 2^20.
    let mut element_budget = file_len.saturating_mul(VIEW_ELEMENTS_PER_BYTE) + (1 << 20);
    let mut tensors: Vec<(String, Array)> = Vec::with_capacity(items.len());
    let mut prefix_stripped = 0;
    for (k, v) in items {
        let Some(name) = pickle.str(*k) else {
            return Err(LayersError::parse(
                path,
                pkl,
                format!(
                    "a state_dict key is a {}, expected a string",
                    pickle.type_name(*k)
                ),
            ));
        };
        let t = match pickle.object(*v) {
            Some(Object::Tensor(t)) => t,
            _ => {
                return Err(LayersError::parse(
                    path,
                    pkl,
                    format!(
                        "state_dict entry `{name}` is a {}, expected a tensor (keys found: {})",
                        pickle.type_name(*v),
                        top_level_keys.join(", ")
                    ),
                ))
            }
        };
        let stripped = match name.strip_prefix(DATA_PARALLEL_PREFIX) {
            Some(rest) => {
                prefix_stripped += 1;
                rest
            }
            None => name,
        };
        if tensors.iter().any(|(n, _)| n == stripped) {
            return Err(LayersError::parse(
                path,
                pkl,
                format!("two state_dict entries map to `{stripped}` once `module.` is stripped"),
            ));
        }
        let array = tensor_data(
            path,
            &zip,
            prefix,
            stripped,
            t,
            file_len,
            &mut element_budget,
        )?;
        tensors.push((stripped.to_string(), array));
    }
    Ok(TorchCheckpoint {
        tensors,
        state_key,
        prefix_stripped,
        epoch,
        top_level_keys,
    })
}

/// The budget of view elements per byte of the archive (see [`read_checkpoint`]'s
/// loop): every stored element takes at least one byte.
const VIEW_ELEMENTS_PER_BYTE: u64 = 4;

fn zip_len(zip: &ZipArchive) -> u64 {
    zip.entries()
        .iter()
        .map(|e| (e.data_offset + e.size) as u64)
        .max()
        .unwrap_or(0)
}

/// Gathers the elements of the strided view `t` into a contiguous array.
fn tensor_data(
    path: &Path,
    zip: &ZipArchive,
    prefix: &str,
    name: &str,
    t: &TensorRef,
    file_len: u64,
    element_budget: &mut u64,
) -> Result<Array> {
    let bad = |msg: String| LayersError::parse(path, format!("tensor `{name}`"), msg);
    let key = &t.storage.key;
    let entry_name = format!("{prefix}data/{key}");
    let entry = zip
        .entry(&entry_name)
        .ok_or_else(|| bad(format!("its storage `{entry_name}` is not in the archive")))?;
    let size = t.storage.dtype.size();
    let numel = t.storage.numel;
    if numel.checked_mul(size as u64) != Some(entry.size as u64) {
        return Err(bad(format!(
            "storage `{key}` should hold {numel} elements of {size} bytes but has {} bytes",
            entry.size
        )));
    }
    let bytes = zip.data(entry)?;
    // Element count of the view, bounded by the file size before allocating.
    let mut count: u64 = 1;
    for &d in &t.shape {
        count = count.saturating_mul(d);
    }
    if count > file_len.max(1) {
        return Err(bad(format!(
            "shape {:?} has {count} elements, more than the file has bytes",
            t.shape
        )));
    }
    if count > *element_budget {
        return Err(bad(format!(
            "shape {:?} brings the elements the state_dict's views gather to more than \
             {VIEW_ELEMENTS_PER_BYTE} per byte of the {file_len}-byte archive (views with \
             stride 0 or one storage shared by many tensors)",
            t.shape
        )));
    }
    *element_budget -= count;
    if count > 0 {
        let mut last = t.offset;
        for (&d, &s) in t.shape.iter().zip(&t.stride) {
            last = last.saturating_add((d - 1).saturating_mul(s));
        }
        if last >= numel {
            return Err(bad(format!(
                "offset {} with shape {:?} and stride {:?} reads element {last} of a {numel}-element storage",
                t.offset, t.shape, t.stride
            )));
        }
    }
    let count = count as usize;
    // Row-major walk over the view; element indices fit because `last < numel`.
    let mut index = Vec::with_capacity(count);
    let dims = t.shape.len();
    let mut pos = vec![0u64; dims];
    for _ in 0..count {
        let e: u64 = t.offset + pos.iter().zip(&t.stride).map(|(p, s)| p * s).sum::<u64>();
        index.push(e as usize * size);
        for d in (0..dims).rev() {
            pos[d] += 1;
            if pos[d] < t.shape[d] {
                break;
            }
            pos[d] = 0;
        }
    }
    fn get<const N: usize>(bytes: &[u8], at: usize) -> [u8; N] {
        let mut a = [0u8; N];
        a.copy_from_slice(&bytes[at..at + N]);
        a
    }
    let data = match t.storage.dtype {
        StorageDtype::F32 => ArrayData::F32(
            index
                .iter()
                .map(|&i| f32::from_le_bytes(get(bytes, i)))
                .collect(),
        ),
        StorageDtype::F64 => ArrayData::F64(
            index
                .iter()
                .map(|&i| f64::from_le_bytes(get(bytes, i)))
                .collect(),
        ),
        StorageDtype::F16 => ArrayData::F32(
            index
                .iter()
                .map(|&i| f16_to_f32(u16::from_le_bytes(get(bytes, i))))
                .collect(),
        ),
        StorageDtype::BF16 => ArrayData::F32(
            index
                .iter()
                .map(|&i| bf16_to_f32(u16::from_le_bytes(get(bytes, i))))
                .collect(),
        ),
        StorageDtype::I64 => ArrayData::I64(
            index
                .iter()
                .map(|&i| i64::from_le_bytes(get(bytes, i)))
                .collect(),
        ),
        StorageDtype::I32 => ArrayData::I32(
            index
                .iter()
                .map(|&i| i32::from_le_bytes(get(bytes, i)))
                .collect(),
        ),
        StorageDtype::I16 => ArrayData::I32(
            index
                .iter()
                .map(|&i| i16::from_le_bytes(get(bytes, i)) as i32)
                .collect(),
        ),
        StorageDtype::I8 => ArrayData::I32(index.iter().map(|&i| bytes[i] as i8 as i32).collect()),
        StorageDtype::U8 => ArrayData::I32(index.iter().map(|&i| bytes[i] as i32).collect()),
        StorageDtype::Bool => ArrayData::Bool(index.iter().map(|&i| bytes[i] != 0).collect()),
    };
    let shape: Vec<usize> = t.shape.iter().map(|&d| d as usize).collect();
    Array::new(&shape, data)
}

/// Strictly loads the checkpoint's tensors into `params` (PyTorch
/// `load_state_dict(..., strict=True)`): a missing, unexpected or mis-shaped
/// tensor is an error listing each by name, and nothing is changed.
pub fn load_into<T: tensor::Element>(
    params: &mut crate::Params<T>,
    ckpt: &TorchCheckpoint,
    path: &Path,
) -> Result<()> {
    params
        .load_arrays(&ckpt.tensors)
        .map_err(|e| e.at_path(path))
}

#[cfg(test)]
mod tests {
    use super::pickle::StorageRef;
    use super::zip::crc32;
    use super::*;

    /// A stored zip holding `archive/data/0` = `data`.
    fn zip_with(data: &[u8]) -> Vec<u8> {
        let name = b"archive/data/0";
        let crc = crc32(data);
        let u16le = |v: usize| (v as u16).to_le_bytes();
        let u32le = |v: u32| v.to_le_bytes();
        let mut z = Vec::new();
        z.extend(u32le(0x0403_4b50));
        z.extend([20, 0, 0, 0, 0, 0, 0, 0, 0, 0]); // version, flags, method, time, date
        z.extend(u32le(crc));
        z.extend(u32le(data.len() as u32));
        z.extend(u32le(data.len() as u32));
        z.extend(u16le(name.len()));
        z.extend(u16le(0));
        z.extend(name);
        z.extend(data);
        let cd = z.len();
        z.extend(u32le(0x0201_4b50));
        z.extend([20, 0, 20, 0, 0, 0, 0, 0, 0, 0, 0, 0]); // made, needed, flags, method, time, date
        z.extend(u32le(crc));
        z.extend(u32le(data.len() as u32));
        z.extend(u32le(data.len() as u32));
        z.extend(u16le(name.len()));
        z.extend([0; 12]); // extra, comment, disk, internal, external attributes
        z.extend(u32le(0)); // local header offset
        z.extend(name);
        let cd_len = z.len() - cd;
        z.extend(u32le(0x0605_4b50));
        z.extend([0, 0, 0, 0]);
        z.extend(u16le(1));
        z.extend(u16le(1));
        z.extend(u32le(cd_len as u32));
        z.extend(u32le(cd as u32));
        z.extend(u16le(0));
        z
    }

    #[test]
    fn views_of_one_element_repeated_by_many_tensors_are_refused_by_the_element_budget() {
        let zip =
            ZipArchive::from_bytes(Path::new("x.ckpt"), zip_with(&1.5f32.to_le_bytes())).unwrap();
        let file_len = zip_len(&zip);
        // One stored element, broadcast (stride 0) to as many elements as the
        // file has bytes: each view alone passes the per-tensor bound.
        let view = TensorRef {
            storage: StorageRef {
                dtype: StorageDtype::F32,
                key: "0".into(),
                numel: 1,
            },
            offset: 0,
            shape: vec![file_len],
            stride: vec![0],
        };
        let start = file_len * VIEW_ELEMENTS_PER_BYTE + (1 << 20);
        let mut budget = start;
        let mut gathered = 0u64;
        let error = loop {
            match tensor_data(
                Path::new("x.ckpt"),
                &zip,
                "archive/",
                "w",
                &view,
                file_len,
                &mut budget,
            ) {
                Ok(array) => {
                    assert_eq!(array.len() as u64, file_len);
                    gathered += file_len;
                }
                Err(e) => break e.to_string(),
            }
        };
        assert!(
            gathered <= start && start - gathered < file_len,
            "{gathered} of {start}"
        );
        assert!(error.contains("more than 4 per byte"), "{error}");
    }
}

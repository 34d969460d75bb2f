//! safetensors import and export, hand-written, with PyTorch `state_dict`
//! names so weights move both ways (`safetensors.torch.save_file` /
//! `load_file`).
//!
//! Layout of a file:
//!
//! ```text
//! [0, 8)          N: u64 little-endian, the header length
//! [8, 8 + N)      UTF-8 JSON object, optionally padded with trailing spaces:
//!                 { "<name>": {"dtype": "F32", "shape": [2, 3],
//!                              "data_offsets": [begin, end]}, …,
//!                   "__metadata__": {"<key>": "<string>", …} }
//! [8 + N, end)    the data buffer; offsets are relative to its start
//! ```
//!
//! Every tensor is row-major little-endian. A valid file's tensors tile the
//! data buffer exactly: no gaps, no overlaps, nothing after the last one,
//! and `end − begin = numel · dtype size` for each (the rules of the
//! reference implementation). Read: `F32`, `F64`, `I64`, `I32`, `BOOL`, and
//! `F16`/`BF16` widened to `f32`. Written: the dtype of each [`Array`].

use std::collections::BTreeMap;
use std::path::Path;

use serde_json::{Map, Value as Json};
use tensor::Element;

use crate::checkpoint::write_atomic;
use crate::error::{LayersError, Result, MEMORY};
use crate::params::{Array, ArrayData, Params};

/// The reference implementation's limit on the JSON header (100 MB).
pub const MAX_HEADER_LEN: u64 = 100_000_000;

/// The most JSON values a header may hold. A parsed value costs tens of
/// bytes against the 2 a hostile `0,0,0,…` header spends on it, so a 98 MB
/// header would build a 1.5 GB tree; counted before parsing. A tensor takes
/// about 8 values, so the bound allows some 100,000 tensors per file.
pub const MAX_HEADER_VALUES: usize = 1 << 20;

/// An upper bound on the number of JSON values in `text`: one, plus one per
/// `,` and per opening bracket outside strings.
fn json_value_bound(text: &str) -> usize {
    let (mut count, mut in_string, mut escaped) = (1usize, false, false);
    for &b in text.as_bytes() {
        if in_string {
            match (escaped, b) {
                (true, _) => escaped = false,
                (false, b'\\') => escaped = true,
                (false, b'"') => in_string = false,
                _ => {}
            }
        } else {
            match b {
                b'"' => in_string = true,
                b',' | b'[' | b'{' => count += 1,
                _ => {}
            }
        }
    }
    count
}

/// The tensors and string metadata of one file.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SafeTensors {
    /// Tensors in the order of their data in the file.
    pub tensors: Vec<(String, Array)>,
    /// The `__metadata__` map (empty if absent).
    pub metadata: BTreeMap<String, String>,
}

impl SafeTensors {
    /// The tensor called `name`.
    pub fn get(&self, name: &str) -> Option<&Array> {
        self.tensors.iter().find(|(n, _)| n == name).map(|(_, a)| a)
    }
}

fn err(message: impl Into<String>) -> LayersError {
    LayersError::format(Path::new(MEMORY), "safetensors", message)
}

/// Bytes per element of a file dtype we can read.
fn dtype_size(dtype: &str) -> Option<usize> {
    Some(match dtype {
        "F64" | "I64" => 8,
        "F32" | "I32" => 4,
        "F16" | "BF16" => 2,
        "BOOL" => 1,
        _ => return None,
    })
}

/// IEEE binary16 → f32 (exact: every half is representable).
pub fn f16_to_f32(h: u16) -> f32 {
    let sign = if h & 0x8000 != 0 { -1.0f32 } else { 1.0 };
    let exponent = (h >> 10) & 0x1f;
    let mantissa = (h & 0x3ff) as u32;
    match exponent {
        0 => sign * mantissa as f32 * f32::from_bits(0x3380_0000), // × 2^-24
        0x1f => f32::from_bits(((h as u32 & 0x8000) << 16) | 0x7f80_0000 | (mantissa << 13)),
        _ => f32::from_bits(
            ((h as u32 & 0x8000) << 16) | ((exponent as u32 + 112) << 23) | (mantissa << 13),
        ),
    }
}

/// bfloat16 → f32 (the upper half of an f32).
pub fn bf16_to_f32(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

fn decode(name: &str, dtype: &str, bytes: &[u8]) -> Result<ArrayData> {
    fn chunks<const N: usize>(bytes: &[u8]) -> impl Iterator<Item = [u8; N]> + '_ {
        bytes
            .chunks_exact(N)
            // invariant: a slice of fixed length.
            .map(|c| c.try_into().expect("chunks_exact yields N bytes"))
    }
    Ok(match dtype {
        "F32" => ArrayData::F32(chunks::<4>(bytes).map(f32::from_le_bytes).collect()),
        "F64" => ArrayData::F64(chunks::<8>(bytes).map(f64::from_le_bytes).collect()),
        "I64" => ArrayData::I64(chunks::<8>(bytes).map(i64::from_le_bytes).collect()),
        "I32" => ArrayData::I32(chunks::<4>(bytes).map(i32::from_le_bytes).collect()),
        "F16" => ArrayData::F32(
            chunks::<2>(bytes)
                .map(|b| f16_to_f32(u16::from_le_bytes(b)))
                .collect(),
        ),
        "BF16" => ArrayData::F32(
            chunks::<2>(bytes)
                .map(|b| bf16_to_f32(u16::from_le_bytes(b)))
                .collect(),
        ),
        "BOOL" => {
            if let Some(b) = bytes.iter().find(|&&b| b > 1) {
                return Err(err(format!(
                    "tensor {name:?}: BOOL byte {b} is neither 0 nor 1"
                )));
            }
            ArrayData::Bool(bytes.iter().map(|&b| b == 1).collect())
        }
        _ => unreachable!("dtype checked by dtype_size"),
    })
}

fn as_u64(name: &str, field: &str, v: &Json) -> Result<u64> {
    v.as_u64().ok_or_else(|| {
        err(format!(
            "tensor {name:?}: {field} must hold non-negative integers, found {v}"
        ))
    })
}

/// Parses a whole file held in memory (errors name `<memory>`; [`read`]
/// names the path).
pub fn parse(bytes: &[u8]) -> Result<SafeTensors> {
    if bytes.len() < 8 {
        return Err(err(format!(
            "expected an 8-byte header length, the file has only {} bytes",
            bytes.len()
        )));
    }
    // invariant: a slice of fixed length.
    let header_len = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes"));
    let available = (bytes.len() - 8) as u64;
    if header_len > MAX_HEADER_LEN {
        return Err(err(format!(
            "header length {header_len} exceeds the limit of {MAX_HEADER_LEN} bytes"
        )));
    }
    if header_len > available {
        return Err(err(format!(
            "header length {header_len} but only {available} bytes follow (truncated file?)"
        )));
    }
    let header_end = 8 + header_len as usize;
    let text = std::str::from_utf8(&bytes[8..header_end])
        .map_err(|e| err(format!("the header is not UTF-8: {e}")))?;
    if !text.starts_with('{') {
        return Err(err("the header must be a JSON object starting with '{'"));
    }
    let values = json_value_bound(text);
    if values > MAX_HEADER_VALUES {
        return Err(err(format!(
            "the header holds up to {values} JSON values, more than the limit of \
             {MAX_HEADER_VALUES} (about 100,000 tensors)"
        )));
    }
    let json: Json = serde_json::from_str(text.trim_end_matches(' '))
        .map_err(|e| err(format!("the header is not valid JSON: {e}")))?;
    let Json::Object(map) = json else {
        return Err(err("the header must be a JSON object"));
    };
    let data = &bytes[header_end..];

    let mut metadata = BTreeMap::new();
    // (begin, end, name, dtype, shape)
    let mut specs: Vec<(u64, u64, String, String, Vec<usize>)> = Vec::new();
    for (name, spec) in &map {
        if name == "__metadata__" {
            let Json::Object(meta) = spec else {
                return Err(err("__metadata__ must be an object of strings"));
            };
            for (k, v) in meta {
                let Json::String(s) = v else {
                    return Err(err(format!(
                        "__metadata__[{k:?}] must be a string, found {v}"
                    )));
                };
                metadata.insert(k.clone(), s.clone());
            }
            continue;
        }
        let Json::Object(spec) = spec else {
            return Err(err(format!(
                "tensor {name:?}: expected an object, found {spec}"
            )));
        };
        let dtype = match spec.get("dtype") {
            Some(Json::String(d)) => d.clone(),
            other => {
                return Err(err(format!(
                    "tensor {name:?}: expected a string \"dtype\", found {other:?}"
                )))
            }
        };
        let Some(size) = dtype_size(&dtype) else {
            return Err(err(format!(
                "tensor {name:?}: unsupported dtype {dtype:?} (supported: F32, F64, I64, I32, BOOL, F16, BF16)"
            )));
        };
        let Some(Json::Array(shape_json)) = spec.get("shape") else {
            return Err(err(format!("tensor {name:?}: expected an array \"shape\"")));
        };
        let mut shape = Vec::with_capacity(shape_json.len());
        for d in shape_json {
            shape.push(usize::try_from(as_u64(name, "shape", d)?).map_err(|_| {
                err(format!(
                    "tensor {name:?}: a dimension does not fit in usize"
                ))
            })?);
        }
        let offsets = match spec.get("data_offsets") {
            Some(Json::Array(o)) if o.len() == 2 => o,
            other => {
                return Err(err(format!(
                    "tensor {name:?}: expected \"data_offsets\": [begin, end], found {other:?}"
                )))
            }
        };
        let begin = as_u64(name, "data_offsets", &offsets[0])?;
        let end = as_u64(name, "data_offsets", &offsets[1])?;
        if begin > end {
            return Err(err(format!(
                "tensor {name:?}: data_offsets [{begin}, {end}] run backwards"
            )));
        }
        let numel = shape
            .iter()
            .try_fold(1u64, |acc, &d| acc.checked_mul(d as u64));
        let nbytes = numel.and_then(|n| n.checked_mul(size as u64));
        if nbytes != Some(end - begin) {
            return Err(err(format!(
                "tensor {name:?}: {dtype}{shape:?} needs {} bytes but data_offsets [{begin}, {end}] span {}",
                nbytes.map_or("more than 2^64".to_string(), |n| n.to_string()),
                end - begin
            )));
        }
        specs.push((begin, end, name.clone(), dtype, shape));
    }

    specs.sort_by_key(|s| (s.0, s.1));
    let mut cursor = 0u64;
    for (begin, end, name, _, _) in &specs {
        if *begin < cursor {
            return Err(err(format!(
                "tensor {name:?}: data_offsets [{begin}, {end}] overlap the previous tensor (ends at {cursor})"
            )));
        }
        if *begin > cursor {
            return Err(err(format!(
                "tensor {name:?}: data starts at {begin}, leaving a gap after byte {cursor}"
            )));
        }
        cursor = *end;
    }
    if cursor != data.len() as u64 {
        return Err(err(format!(
            "the tensors cover {cursor} data bytes but the buffer holds {} (truncated or padded file?)",
            data.len()
        )));
    }

    let mut tensors = Vec::with_capacity(specs.len());
    for (begin, end, name, dtype, shape) in specs {
        let payload = &data[begin as usize..end as usize];
        let array = Array::new(&shape, decode(&name, &dtype, payload)?)?;
        tensors.push((name, array));
    }
    Ok(SafeTensors { tensors, metadata })
}

/// Reads and validates a file.
pub fn read(path: impl AsRef<Path>) -> Result<SafeTensors> {
    let path = path.as_ref();
    let bytes = crate::read_file(path)
        .map_err(|e| LayersError::io(path, "reading a safetensors file", e))?;
    parse(&bytes).map_err(|e| e.at_path(path))
}

/// The file bytes for `tensors` (data in the given order) and `metadata`.
/// The header is padded with spaces to a multiple of 8 bytes, as the
/// reference writer does, so the data buffer stays aligned.
pub fn serialize(
    tensors: &[(String, Array)],
    metadata: &BTreeMap<String, String>,
) -> Result<Vec<u8>> {
    let mut header = Map::new();
    if !metadata.is_empty() {
        let meta: Map<String, Json> = metadata
            .iter()
            .map(|(k, v)| (k.clone(), Json::String(v.clone())))
            .collect();
        header.insert("__metadata__".into(), Json::Object(meta));
    }
    let mut offset = 0u64;
    for (name, array) in tensors {
        if name == "__metadata__" || header.contains_key(name) {
            return Err(LayersError::InvalidArgument {
                op: "safetensors::serialize",
                message: format!("tensor name {name:?} is reserved or repeated"),
            });
        }
        let (dtype, size) = match array.data {
            ArrayData::F32(_) => ("F32", 4),
            ArrayData::F64(_) => ("F64", 8),
            ArrayData::I64(_) => ("I64", 8),
            ArrayData::I32(_) => ("I32", 4),
            ArrayData::Bool(_) => ("BOOL", 1),
        };
        let end = offset + (array.len() * size) as u64;
        let mut spec = Map::new();
        spec.insert("dtype".into(), Json::String(dtype.into()));
        spec.insert(
            "shape".into(),
            Json::Array(array.shape.iter().map(|&d| Json::from(d as u64)).collect()),
        );
        spec.insert(
            "data_offsets".into(),
            Json::Array(vec![Json::from(offset), Json::from(end)]),
        );
        header.insert(name.clone(), Json::Object(spec));
        offset = end;
    }
    let mut text =
        serde_json::to_string(&Json::Object(header)).map_err(|e| LayersError::InvalidArgument {
            op: "safetensors::serialize",
            message: format!("cannot encode the header: {e}"),
        })?;
    while text.len() % 8 != 0 {
        text.push(' ');
    }
    let mut out = Vec::with_capacity(8 + text.len() + offset as usize);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(text.as_bytes());
    for (_, array) in tensors {
        array.data.extend_le_bytes(&mut out);
    }
    Ok(out)
}

/// Writes a file atomically (temporary file, then rename).
pub fn write(
    path: impl AsRef<Path>,
    tensors: &[(String, Array)],
    metadata: &BTreeMap<String, String>,
) -> Result<()> {
    write_atomic(path.as_ref(), &serialize(tensors, metadata)?)
}

/// Exports every parameter and buffer under its state_dict name
/// (`torch.load_state_dict(safetensors.torch.load_file(path))` reads it).
pub fn save_params<T: Element>(
    params: &Params<T>,
    path: impl AsRef<Path>,
    metadata: &BTreeMap<String, String>,
) -> Result<()> {
    write(path, &params.to_arrays(), metadata)
}

/// Strictly loads a file into `params` (PyTorch
/// `load_state_dict(load_file(path), strict=True)`): the error lists every
/// missing, unexpected or mis-shaped tensor; on error nothing changes.
pub fn load_params<T: Element>(params: &mut Params<T>, path: impl AsRef<Path>) -> Result<()> {
    let path = path.as_ref();
    let file = read(path)?;
    params.load_arrays_from_file(&file.tensors, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Vec<(String, Array)> {
        vec![
            (
                "a.weight".into(),
                Array::new(
                    &[2, 3],
                    ArrayData::F32(vec![1.0, -2.5, 3.0, 0.0, 1e-30, -7.0]),
                )
                .unwrap(),
            ),
            (
                "a.num_batches_tracked".into(),
                Array::new(&[], ArrayData::I64(vec![12345678901])).unwrap(),
            ),
            (
                "b".into(),
                Array::new(&[3], ArrayData::F64(vec![0.1, 0.2, f64::MAX])).unwrap(),
            ),
            (
                "empty".into(),
                Array::new(&[0, 4], ArrayData::F32(vec![])).unwrap(),
            ),
            (
                "mask".into(),
                Array::new(&[2], ArrayData::Bool(vec![true, false])).unwrap(),
            ),
        ]
    }

    #[test]
    fn round_trips_every_dtype_and_metadata() {
        let mut meta = BTreeMap::new();
        meta.insert("format".to_string(), "pt".to_string());
        let bytes = serialize(&sample(), &meta).unwrap();
        assert_eq!((bytes.len() - sample_data_len()) % 8, 0);
        let file = parse(&bytes).unwrap();
        assert_eq!(file.metadata, meta);
        let mut expected = sample();
        // Parsed in data order; the zero-size tensor sits at the offset where it was written.
        expected.sort_by_key(|(n, _)| n.clone());
        let mut got = file.tensors.clone();
        got.sort_by_key(|(n, _)| n.clone());
        assert_eq!(got, expected);
    }

    fn sample_data_len() -> usize {
        6 * 4 + 8 + 3 * 8 + 2
    }

    #[test]
    fn half_precision_conversions() {
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x7bff), 65504.0);
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
        assert_eq!(f16_to_f32(0x8000).to_bits(), (-0.0f32).to_bits());
        assert_eq!(f16_to_f32(0x7c00), f32::INFINITY);
        assert!(f16_to_f32(0x7e00).is_nan());
        assert_eq!(f16_to_f32(0x3555), 0.33325195);
        assert_eq!(bf16_to_f32(0x3f80), 1.0);
        assert_eq!(bf16_to_f32(0xc0a0), -5.0);
    }

    fn file_with_header(header: &str, data: &[u8]) -> Vec<u8> {
        let mut out = (header.len() as u64).to_le_bytes().to_vec();
        out.extend_from_slice(header.as_bytes());
        out.extend_from_slice(data);
        out
    }

    #[test]
    fn a_header_of_millions_of_tiny_values_is_refused_before_parsing() {
        let mut header = String::from("{\"__metadata__\":{\"a\":\"x,[{\\\",\"},\"t\":[");
        header.push_str(&"0,".repeat(MAX_HEADER_VALUES));
        header.push_str("0]}");
        let e = parse(&file_with_header(&header, &[]))
            .unwrap_err()
            .to_string();
        assert!(e.contains("more than the limit of 1048576"), "{e}");
        // Commas and brackets inside strings (with an escaped quote) do not count.
        assert_eq!(json_value_bound("{\"a\":\"x,[{\\\",\"}"), 2);
    }

    #[test]
    fn malformed_headers_give_clear_errors() {
        let cases = [
            (
                r#"{"x":{"dtype":"F32","shape":[2],"data_offsets":[0,4]}}"#,
                8,
                "needs 8 bytes",
            ),
            (
                r#"{"x":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}"#,
                8,
                "cover 4 data bytes",
            ),
            (
                r#"{"x":{"dtype":"U8","shape":[1],"data_offsets":[0,1]}}"#,
                1,
                "unsupported dtype",
            ),
            (
                r#"{"x":{"dtype":"F32","shape":[1],"data_offsets":[4,0]}}"#,
                4,
                "backwards",
            ),
            (
                r#"{"x":{"dtype":"F32","shape":[1],"data_offsets":[0,4]},"y":{"dtype":"F32","shape":[1],"data_offsets":[2,6]}}"#,
                6,
                "overlap",
            ),
            (
                r#"{"x":{"dtype":"F32","shape":[1],"data_offsets":[4,8]}}"#,
                8,
                "gap",
            ),
            (
                r#"{"x":{"dtype":"F32","shape":[-1],"data_offsets":[0,4]}}"#,
                4,
                "non-negative",
            ),
            (
                r#"{"x":{"dtype":"F32","shape":[4294967296,4294967296,16],"data_offsets":[0,4]}}"#,
                4,
                "more than 2^64",
            ),
            (r#"{"x":{"dtype":"F32"}}"#, 0, "shape"),
            (r#"{"__metadata__":{"k":1}}"#, 0, "must be a string"),
            (r#"[1,2]"#, 0, "starting with '{'"),
            (r#"{"x":"#, 0, "not valid JSON"),
            (
                r#"{"m":{"dtype":"BOOL","shape":[1],"data_offsets":[0,1]}}"#,
                1,
                "neither 0 nor 1",
            ),
        ];
        for (header, data_len, needle) in cases {
            let data = vec![7u8; data_len];
            let e = parse(&file_with_header(header, &data))
                .unwrap_err()
                .to_string();
            assert!(e.contains(needle), "{header}: {e}");
            assert!(e.contains("<memory>"), "{e}");
        }
        let e = parse(&[1, 2, 3]).unwrap_err().to_string();
        assert!(e.contains("only 3 bytes"), "{e}");
        let mut big = u64::MAX.to_le_bytes().to_vec();
        big.push(b'{');
        assert!(parse(&big)
            .unwrap_err()
            .to_string()
            .contains("exceeds the limit"));
        let mut long = 50u64.to_le_bytes().to_vec();
        long.extend_from_slice(b"{}");
        assert!(parse(&long).unwrap_err().to_string().contains("truncated"));
    }

    #[test]
    fn rejects_reserved_and_duplicate_names() {
        let a = Array::new(&[1], ArrayData::F32(vec![1.0])).unwrap();
        let dup = vec![("x".to_string(), a.clone()), ("x".to_string(), a.clone())];
        assert!(serialize(&dup, &BTreeMap::new()).is_err());
        let reserved = vec![("__metadata__".to_string(), a)];
        assert!(serialize(&reserved, &BTreeMap::new()).is_err());
    }
}

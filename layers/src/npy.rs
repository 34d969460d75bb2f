//! NumPy `.npy` read and write (format versions 1.0, 2.0 and 3.0, C order).
//!
//! Layout: the magic `\x93NUMPY`, major and minor version bytes, the header
//! length (u16 LE in 1.0, u32 LE in 2.0/3.0), then an ASCII (3.0: UTF-8)
//! Python dict literal such as
//! `{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }` padded with
//! spaces and a final `\n`, then the raw row-major data.
//!
//! Supported dtypes: `<f4` → F32, `<f8` → F64, `<i8` → I64, `<i4` → I32,
//! `|b1` → Bool. Fortran-ordered arrays, big-endian data and any other dtype
//! are refused with an error naming them. Writing uses version 1.0 (2.0 if
//! the header does not fit in 65535 bytes) and pads the header so the data
//! starts on a 64-byte boundary, as `numpy.save` does.
//!
//! NumPy equivalent: `np.save(path, np.ascontiguousarray(a))` / `np.load(path)`.

use std::path::Path;

use tensor::{Element, Tensor};

use crate::checkpoint::write_atomic;
use crate::error::{LayersError, Result, MEMORY};
use crate::params::{Array, ArrayData};

const MAGIC: &[u8; 6] = b"\x93NUMPY";

fn err(message: impl Into<String>) -> LayersError {
    LayersError::format(Path::new(MEMORY), "npy", message)
}

/// One value of the header dict.
#[derive(Debug, PartialEq)]
enum Literal {
    Str(String),
    Bool(bool),
    Tuple(Vec<u64>),
}

/// A cursor over the header text; parses the small subset of Python
/// literal syntax that NumPy writes.
struct HeaderParser<'a> {
    text: &'a [u8],
    pos: usize,
}

impl HeaderParser<'_> {
    fn skip_ws(&mut self) {
        while self.pos < self.text.len() && self.text[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
    }

    fn peek(&mut self) -> Option<u8> {
        self.skip_ws();
        self.text.get(self.pos).copied()
    }

    fn expect(&mut self, c: u8) -> Result<()> {
        match self.peek() {
            Some(found) if found == c => {
                self.pos += 1;
                Ok(())
            }
            found => Err(err(format!(
                "header: expected '{}' at byte {}, found {}",
                c as char,
                self.pos,
                found.map_or("the end".to_string(), |f| format!("'{}'", f as char))
            ))),
        }
    }

    fn string(&mut self) -> Result<String> {
        let quote = match self.peek() {
            Some(q @ (b'\'' | b'"')) => q,
            _ => {
                return Err(err(format!(
                    "header: expected a quoted string at byte {}",
                    self.pos
                )))
            }
        };
        self.pos += 1;
        let start = self.pos;
        while self.pos < self.text.len() && self.text[self.pos] != quote {
            self.pos += 1;
        }
        if self.pos >= self.text.len() {
            return Err(err("header: unterminated string"));
        }
        let s = String::from_utf8_lossy(&self.text[start..self.pos]).into_owned();
        self.pos += 1;
        Ok(s)
    }

    fn integer(&mut self) -> Result<u64> {
        self.skip_ws();
        let start = self.pos;
        while self.pos < self.text.len() && self.text[self.pos].is_ascii_digit() {
            self.pos += 1;
        }
        let digits = std::str::from_utf8(&self.text[start..self.pos]).unwrap_or("");
        digits
            .parse::<u64>()
            .map_err(|_| err(format!("header: expected a dimension at byte {start}")))
    }

    fn value(&mut self) -> Result<Literal> {
        match self.peek() {
            Some(b'\'' | b'"') => Ok(Literal::Str(self.string()?)),
            Some(b'(') => {
                self.pos += 1;
                let mut dims = Vec::new();
                loop {
                    if self.peek() == Some(b')') {
                        self.pos += 1;
                        return Ok(Literal::Tuple(dims));
                    }
                    dims.push(self.integer()?);
                    match self.peek() {
                        Some(b',') => self.pos += 1,
                        Some(b')') => {}
                        _ => return Err(err("header: malformed shape tuple")),
                    }
                }
            }
            _ => {
                let rest = &self.text[self.pos..];
                if rest.starts_with(b"True") {
                    self.pos += 4;
                    Ok(Literal::Bool(true))
                } else if rest.starts_with(b"False") {
                    self.pos += 5;
                    Ok(Literal::Bool(false))
                } else {
                    Err(err(format!(
                        "header: expected a string, a tuple, True or False at byte {}",
                        self.pos
                    )))
                }
            }
        }
    }

    fn dict(&mut self) -> Result<Vec<(String, Literal)>> {
        self.expect(b'{')?;
        let mut items = Vec::new();
        loop {
            if self.peek() == Some(b'}') {
                self.pos += 1;
                return Ok(items);
            }
            let key = self.string()?;
            self.expect(b':')?;
            let value = self.value()?;
            items.push((key, value));
            match self.peek() {
                Some(b',') => self.pos += 1,
                Some(b'}') => {}
                _ => return Err(err("header: expected ',' or '}' after a dict entry")),
            }
        }
    }
}

/// Parses a whole `.npy` file held in memory.
pub fn parse(bytes: &[u8]) -> Result<Array> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err(err(
            "expected the magic \\x93NUMPY and a version (file too short or not npy)",
        ));
    }
    let (major, minor) = (bytes[6], bytes[7]);
    let (header_len, header_start) = match major {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10usize),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(err("truncated: the 4-byte header length is cut off"));
            }
            (
                // invariant: a slice of fixed length.
                u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes")) as usize,
                12,
            )
        }
        _ => {
            return Err(err(format!(
                "unsupported format version {major}.{minor} (expected 1.0, 2.0 or 3.0)"
            )))
        }
    };
    let data_start = header_start
        .checked_add(header_len)
        .filter(|&end| end <= bytes.len())
        .ok_or_else(|| {
            err(format!(
                "header length {header_len} runs past the end of the {}-byte file (truncated?)",
                bytes.len()
            ))
        })?;
    let mut parser = HeaderParser {
        text: &bytes[header_start..data_start],
        pos: 0,
    };
    let items = parser.dict()?;
    let find = |key: &str| items.iter().find(|(k, _)| k == key).map(|(_, v)| v);
    let descr = match find("descr") {
        Some(Literal::Str(d)) => d.clone(),
        _ => return Err(err("header: expected a string 'descr'")),
    };
    match find("fortran_order") {
        Some(Literal::Bool(false)) => {}
        Some(Literal::Bool(true)) => {
            return Err(err(
                "fortran_order is True; only C-order arrays are supported (save np.ascontiguousarray(a))",
            ))
        }
        _ => return Err(err("header: expected a boolean 'fortran_order'")),
    }
    let shape: Vec<usize> = match find("shape") {
        Some(Literal::Tuple(dims)) => dims
            .iter()
            .map(|&d| usize::try_from(d).map_err(|_| err("a dimension does not fit in usize")))
            .collect::<Result<_>>()?,
        _ => return Err(err("header: expected a tuple 'shape'")),
    };
    let size: usize = match descr.as_str() {
        "<f8" | "<i8" => 8,
        "<f4" | "<i4" => 4,
        "|b1" => 1,
        other => {
            return Err(err(format!(
                "unsupported dtype {other:?} (supported: '<f4', '<f8', '<i8', '<i4', '|b1')"
            )))
        }
    };
    let nbytes = shape
        .iter()
        .try_fold(size, |acc, &d| acc.checked_mul(d))
        .ok_or_else(|| err(format!("shape {shape:?} is too large")))?;
    let data = &bytes[data_start..];
    if data.len() != nbytes {
        return Err(err(format!(
            "{descr}{shape:?} needs {nbytes} data bytes, the file has {} (truncated or trailing data)",
            data.len()
        )));
    }
    fn chunks<const N: usize>(bytes: &[u8]) -> impl Iterator<Item = [u8; N]> + '_ {
        bytes
            .chunks_exact(N)
            // invariant: a slice of fixed length.
            .map(|c| c.try_into().expect("chunks_exact yields N bytes"))
    }
    let values = match descr.as_str() {
        "<f4" => ArrayData::F32(chunks::<4>(data).map(f32::from_le_bytes).collect()),
        "<f8" => ArrayData::F64(chunks::<8>(data).map(f64::from_le_bytes).collect()),
        "<i8" => ArrayData::I64(chunks::<8>(data).map(i64::from_le_bytes).collect()),
        "<i4" => ArrayData::I32(chunks::<4>(data).map(i32::from_le_bytes).collect()),
        _ => {
            if let Some(b) = data.iter().find(|&&b| b > 1) {
                return Err(err(format!("bool byte {b} is neither 0 nor 1")));
            }
            ArrayData::Bool(data.iter().map(|&b| b == 1).collect())
        }
    };
    Array::new(&shape, values)
}

/// Reads a `.npy` file.
pub fn read(path: impl AsRef<Path>) -> Result<Array> {
    let path = path.as_ref();
    let bytes =
        crate::read_file(path).map_err(|e| LayersError::io(path, "reading an npy file", e))?;
    parse(&bytes).map_err(|e| e.at_path(path))
}

/// Reads a float `.npy` file (`<f4` or `<f8`) as a tensor of precision `T`.
pub fn read_tensor<T: Element>(path: impl AsRef<Path>) -> Result<Tensor<T>> {
    let path = path.as_ref();
    read(path)?.to_tensor().map_err(|e| match e {
        LayersError::BadTensor { found, .. } => LayersError::format(
            path,
            "npy",
            format!("expected float data ('<f4' or '<f8'), found {found}"),
        ),
        other => other,
    })
}

/// The file bytes of `array`.
pub fn to_bytes(array: &Array) -> Vec<u8> {
    let descr = match array.data {
        ArrayData::F32(_) => "<f4",
        ArrayData::F64(_) => "<f8",
        ArrayData::I64(_) => "<i8",
        ArrayData::I32(_) => "<i4",
        ArrayData::Bool(_) => "|b1",
    };
    let shape = match array.shape.as_slice() {
        [] => "()".to_string(),
        [d] => format!("({d},)"),
        dims => format!(
            "({})",
            dims.iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
    let v1 = header.len() + 64 <= u16::MAX as usize;
    let prefix = if v1 { 10 } else { 12 };
    while (prefix + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = Vec::with_capacity(prefix + header.len() + array.len() * 8);
    out.extend_from_slice(MAGIC);
    if v1 {
        out.extend_from_slice(&[1, 0]);
        out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    } else {
        out.extend_from_slice(&[2, 0]);
        out.extend_from_slice(&(header.len() as u32).to_le_bytes());
    }
    out.extend_from_slice(header.as_bytes());
    array.data.extend_le_bytes(&mut out);
    out
}

/// Writes `array` as a `.npy` file (atomically).
pub fn write(path: impl AsRef<Path>, array: &Array) -> Result<()> {
    write_atomic(path.as_ref(), &to_bytes(array))
}

/// Writes a float tensor as `<f4` (T = f32) or `<f8` (T = f64).
pub fn write_tensor<T: Element>(path: impl AsRef<Path>, t: &Tensor<T>) -> Result<()> {
    write(path, &Array::from_tensor(t))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_header(major: u8, header: &str, data: &[u8]) -> Vec<u8> {
        let mut out = MAGIC.to_vec();
        out.push(major);
        out.push(0);
        if major == 1 {
            out.extend_from_slice(&(header.len() as u16).to_le_bytes());
        } else {
            out.extend_from_slice(&(header.len() as u32).to_le_bytes());
        }
        out.extend_from_slice(header.as_bytes());
        out.extend_from_slice(data);
        out
    }

    #[test]
    fn round_trips_every_dtype_and_rank() {
        let arrays = [
            Array::new(
                &[2, 3],
                ArrayData::F32((0..6).map(|i| i as f32 - 2.5).collect()),
            )
            .unwrap(),
            Array::new(&[4], ArrayData::F64(vec![0.1, -0.2, 1e300, 0.0])).unwrap(),
            Array::new(&[], ArrayData::I64(vec![-9_000_000_000])).unwrap(),
            Array::new(&[1, 2, 1], ArrayData::I32(vec![i32::MIN, 7])).unwrap(),
            Array::new(&[3], ArrayData::Bool(vec![true, false, true])).unwrap(),
            Array::new(&[0, 5], ArrayData::F32(vec![])).unwrap(),
        ];
        for a in arrays {
            let bytes = to_bytes(&a);
            let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
            assert_eq!((10 + header_len) % 64, 0);
            assert_eq!(parse(&bytes).unwrap(), a);
        }
    }

    #[test]
    fn reads_version_2_and_double_quotes_and_odd_spacing() {
        let header = "{\"descr\":\"<f8\",\"shape\":(2,),\"fortran_order\":False}\n";
        let data: Vec<u8> = [1.5f64, -3.0]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let a = parse(&with_header(2, header, &data)).unwrap();
        assert_eq!(a.data, ArrayData::F64(vec![1.5, -3.0]));
    }

    #[test]
    fn refuses_fortran_order_other_dtypes_and_bad_lengths() {
        let cases = [
            (
                "{'descr': '<f4', 'fortran_order': True, 'shape': (1,), }",
                4,
                "fortran_order is True",
            ),
            (
                "{'descr': '>f4', 'fortran_order': False, 'shape': (1,), }",
                4,
                "unsupported dtype \">f4\"",
            ),
            (
                "{'descr': '<u2', 'fortran_order': False, 'shape': (1,), }",
                2,
                "unsupported dtype",
            ),
            (
                "{'descr': '<f4', 'fortran_order': False, 'shape': (2,), }",
                4,
                "needs 8 data bytes",
            ),
            (
                "{'descr': '<f4', 'fortran_order': False, 'shape': (1,), }",
                5,
                "trailing",
            ),
            ("{'descr': '<f4', 'fortran_order': False }", 4, "'shape'"),
            (
                "{'descr': '<f4', 'fortran_order': 0, 'shape': (1,), }",
                4,
                "expected a string, a tuple",
            ),
            ("{'descr': '<f4', 'shape': (1,2", 4, "malformed shape"),
            (
                "{'descr': '|b1', 'fortran_order': False, 'shape': (1,), }",
                1,
                "neither 0 nor 1",
            ),
        ];
        for (header, n, needle) in cases {
            let e = parse(&with_header(1, header, &vec![2u8; n]))
                .unwrap_err()
                .to_string();
            assert!(e.contains(needle), "{header}: {e}");
        }
        let e = parse(b"\x93NUMPY\x04\x00\x00\x00").unwrap_err().to_string();
        assert!(e.contains("version 4.0"), "{e}");
        assert!(parse(b"PK\x03\x04")
            .unwrap_err()
            .to_string()
            .contains("magic"));
    }
}

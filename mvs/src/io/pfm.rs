//! PFM float images (SPEC §10.3): `Pf` (1 channel) or `PF` (3 channels),
//! `W H`, a scale whose sign gives the byte order (negative = little-endian),
//! then `W·H·C` float32 values with rows stored bottom to top.

use super::{read_bytes, write_atomic};
use crate::error::{MvsError, Result};
use std::path::Path;
use tensor::Tensor;

/// Reads a PFM into a top-to-bottom tensor: `[H, W]` for `Pf`, `[H, W, 3]`
/// for `PF`. Either byte order. The body must hold exactly `W·H·C` values.
pub fn read_pfm(path: &Path) -> Result<Tensor> {
    parse_pfm(path, &read_bytes(path)?)
}

/// What a PFM header says: the size, the channels, the byte order and where
/// the `W·H·C` float32 values start.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PfmHeader {
    pub width: usize,
    pub height: usize,
    pub channels: usize,
    pub little_endian: bool,
    /// Byte offset of the pixel data (the header's length).
    pub data_start: usize,
}

impl PfmHeader {
    /// Values in the body, `W·H·C` (bounded when parsed: its byte count fits `usize`).
    pub fn count(&self) -> usize {
        self.width * self.height * self.channels
    }
}

/// The header of the PFM at the start of `bytes` (`path` is only used in
/// errors); the body is not looked at.
fn parse_header(path: &Path, bytes: &[u8]) -> Result<PfmHeader> {
    let mut pos = 0;
    let mut header_line = |what: &str, line: usize| -> Result<String> {
        let rest = &bytes[pos..];
        // Headers are short; a missing newline within 256 bytes means garbage.
        let end = rest
            .iter()
            .take(256)
            .position(|&b| b == b'\n')
            .ok_or_else(|| {
                MvsError::parse(
                    path,
                    format!("header line {line}"),
                    format!("expected {what} terminated by a newline"),
                )
            })?;
        let text = std::str::from_utf8(&rest[..end]).map_err(|_| {
            MvsError::parse(
                path,
                format!("header line {line}"),
                format!("expected {what} as ASCII text"),
            )
        })?;
        pos += end + 1;
        Ok(text.trim().to_string())
    };
    let magic = header_line("`Pf` or `PF`", 1)?;
    let channels = match magic.as_str() {
        "Pf" => 1,
        "PF" => 3,
        other => {
            return Err(MvsError::parse(
                path,
                "header line 1",
                format!(
                    "expected `Pf` (1 channel) or `PF` (3 channels), got `{}`",
                    super::cam::shorten(other)
                ),
            ))
        }
    };
    let dims = header_line("`W H`", 2)?;
    let parsed: Vec<Option<usize>> = dims.split_whitespace().map(|t| t.parse().ok()).collect();
    let (width, height) = match parsed.as_slice() {
        [Some(w), Some(h)] if *w > 0 && *h > 0 => (*w, *h),
        _ => {
            return Err(MvsError::parse(
                path,
                "header line 2",
                format!(
                    "expected two positive integers `W H`, got `{}`",
                    super::cam::shorten(&dims)
                ),
            ))
        }
    };
    let scale_text = header_line("the scale", 3)?;
    let scale: f64 = scale_text
        .parse()
        .ok()
        .filter(|s: &f64| s.is_finite() && *s != 0.0)
        .ok_or_else(|| {
            MvsError::parse(
                path,
                "header line 3",
                format!(
                    "expected a non-zero scale (negative = little-endian), got `{}`",
                    super::cam::shorten(&scale_text)
                ),
            )
        })?;
    width
        .checked_mul(height)
        .and_then(|n| n.checked_mul(channels))
        .filter(|n| n.checked_mul(4).is_some())
        .ok_or_else(|| {
            MvsError::parse(
                path,
                "header line 2",
                format!("size {width} x {height} is too large"),
            )
        })?;
    Ok(PfmHeader {
        width,
        height,
        channels,
        little_endian: scale < 0.0,
        data_start: pos,
    })
}

/// The header of the PFM file at `path` and a check that the file holds
/// exactly its `W·H·C` values, reading only the header: what a command plans
/// with before it loads the maps.
pub fn read_pfm_header(path: &Path) -> Result<PfmHeader> {
    use std::io::Read;
    let file = std::fs::File::open(path).map_err(|e| MvsError::io(path, "opening", e))?;
    let len = file
        .metadata()
        .map_err(|e| MvsError::io(path, "reading the size of", e))?
        .len();
    // three header lines of at most 256 bytes each
    let mut head = Vec::with_capacity(3 * 257);
    file.take(3 * 257)
        .read_to_end(&mut head)
        .map_err(|e| MvsError::io(path, "reading", e))?;
    let header = parse_header(path, &head)?;
    let expected = header.data_start as u64 + 4 * header.count() as u64;
    if len != expected {
        return Err(MvsError::parse(
            path,
            "pixel data",
            format!(
                "expected {} bytes ({} x {} x {} float32), got {}",
                4 * header.count(),
                header.width,
                header.height,
                header.channels,
                len.saturating_sub(header.data_start as u64)
            ),
        ));
    }
    Ok(header)
}

/// [`read_pfm`] on bytes in memory (`path` is only used in errors).
pub fn parse_pfm(path: &Path, bytes: &[u8]) -> Result<Tensor> {
    let PfmHeader {
        width,
        height,
        channels,
        little_endian,
        data_start: pos,
    } = parse_header(path, bytes)?;
    let count = width * height * channels;
    let body = &bytes[pos..];
    if body.len() != count * 4 {
        return Err(MvsError::parse(
            path,
            "pixel data",
            format!(
                "expected {} bytes ({width} x {height} x {channels} float32), got {}",
                count * 4,
                body.len()
            ),
        ));
    }
    let row_len = width * channels;
    let mut data = vec![0f32; count];
    for (stored_row, chunk) in body.chunks_exact(row_len * 4).enumerate() {
        let out_row = height - 1 - stored_row; // rows are stored bottom to top
        let out = &mut data[out_row * row_len..(out_row + 1) * row_len];
        for (value, b) in out.iter_mut().zip(chunk.chunks_exact(4)) {
            let raw = [b[0], b[1], b[2], b[3]];
            *value = if little_endian {
                f32::from_le_bytes(raw)
            } else {
                f32::from_be_bytes(raw)
            };
        }
    }
    let shape: Vec<usize> = if channels == 1 {
        vec![height, width]
    } else {
        vec![height, width, 3]
    };
    Ok(Tensor::from_vec(&shape, data)?)
}

/// Byte order of a written PFM.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Endian {
    Little,
    Big,
}

/// Writes `[H, W]` (as `Pf`) or `[H, W, 3]` (as `PF`) little-endian with
/// scale `-1.000000`, rows bottom to top (SPEC §10.3).
pub fn write_pfm(path: &Path, image: &Tensor) -> Result<()> {
    write_atomic(path, &encode_pfm(image, Endian::Little)?)
}

/// The bytes of a PFM file in the given byte order (scale `∓1.000000`).
pub fn encode_pfm(image: &Tensor, endian: Endian) -> Result<Vec<u8>> {
    let (height, width, channels) = match image.shape() {
        &[h, w] => (h, w, 1),
        &[h, w, 3] => (h, w, 3),
        other => {
            return Err(MvsError::invalid(
                "image",
                format!("a PFM holds [H, W] or [H, W, 3], got shape {other:?}"),
            ))
        }
    };
    let (magic, scale) = match (channels, endian) {
        (1, Endian::Little) => ("Pf", "-1.000000"),
        (1, Endian::Big) => ("Pf", "1.000000"),
        (_, Endian::Little) => ("PF", "-1.000000"),
        (_, Endian::Big) => ("PF", "1.000000"),
    };
    let mut out = format!("{magic}\n{width} {height}\n{scale}\n").into_bytes();
    out.reserve(image.numel() * 4);
    let row_len = width * channels;
    for row in (0..height).rev() {
        for &v in &image.data()[row * row_len..(row + 1) * row_len] {
            out.extend_from_slice(&match endian {
                Endian::Little => v.to_le_bytes(),
                Endian::Big => v.to_be_bytes(),
            });
        }
    }
    Ok(out)
}

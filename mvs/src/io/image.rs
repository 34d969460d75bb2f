//! PNG / JPEG images through the `image` crate.
//!
//! In memory an RGB image is a `[3, H, W]` f32 tensor with values in `[0, 1]`
//! (8-bit value ÷ 255, no normalisation — SPEC §7.1, §13.17).

use super::{read_bytes, write_atomic};
use crate::error::{MvsError, Result};
use image::{ExtendedColorType, ImageEncoder};
use std::path::Path;
use tensor::Tensor;

fn decode(path: &Path) -> Result<image::DynamicImage> {
    decode_bytes(path, &read_bytes(path)?)
}

/// Default pixel budget of one decoded image: 50 megapixels (a 8192 × 6144
/// photograph; DTU's 1200 × 1600 is 1.9). A decoded RGB image takes 3 bytes
/// a pixel and its `[3, H, W]` f32 tensor 12 more, so the default bounds one
/// image at 750 MB however small its compressed file is.
pub const DEFAULT_MAX_PIXELS: u64 = 50_000_000;

/// Environment variable that raises (or lowers) the pixel budget: a pixel count.
pub const MAX_PIXELS_ENV: &str = "LAMVS_MAX_PIXELS";

/// The pixel budget in force: `LAMVS_MAX_PIXELS` if set to a positive integer,
/// else [`DEFAULT_MAX_PIXELS`].
pub fn max_pixels() -> u64 {
    std::env::var(MAX_PIXELS_ENV)
        .ok()
        .and_then(|v| v.trim().parse::<u64>().ok())
        .filter(|&v| v > 0)
        .unwrap_or(DEFAULT_MAX_PIXELS)
}

fn decode_bytes(path: &Path, bytes: &[u8]) -> Result<image::DynamicImage> {
    decode_with_budget(path, bytes, max_pixels())
}

/// Decodes `bytes` after reading only the header's size: an image of more
/// than `budget` pixels is refused before its pixels are allocated (a 62 KB
/// PNG can claim 8000 × 8000). The decoder's own allocation limit is set
/// to the budget's worst case (16 bytes a pixel) as a second guard.
pub fn decode_with_budget(path: &Path, bytes: &[u8], budget: u64) -> Result<image::DynamicImage> {
    let image_err = |e: image::ImageError| MvsError::Image {
        path: path.to_path_buf(),
        message: format!("cannot decode: {e}"),
    };
    let reader = || {
        image::ImageReader::new(std::io::Cursor::new(bytes))
            .with_guessed_format()
            .map_err(|e| MvsError::io(path, "reading the image header", e))
    };
    if bytes.starts_with(&[0xFF, 0xD8]) {
        jpeg_complete(bytes).map_err(|message| MvsError::Image {
            path: path.to_path_buf(),
            message,
        })?;
    }
    let (w, h) = reader()?.into_dimensions().map_err(image_err)?;
    let pixels = u64::from(w) * u64::from(h);
    if pixels > budget {
        return Err(MvsError::Image {
            path: path.to_path_buf(),
            message: format!(
                "{h} x {w} = {pixels} pixels exceeds the pixel budget of {budget} \
                 (set {MAX_PIXELS_ENV} to raise it)"
            ),
        });
    }
    let mut limits = image::Limits::default();
    limits.max_alloc = Some(budget.saturating_mul(16).max(1 << 20));
    let mut decoder = reader()?;
    decoder.limits(limits);
    decoder.decode().map_err(image_err)
}

/// Reads a colour (or grey, expanded) image as `[3, H, W]` in `[0, 1]`.
pub fn read_rgb(path: &Path) -> Result<Tensor> {
    parse_rgb(path, &read_bytes(path)?)
}

/// [`read_rgb`] on encoded bytes in memory (`path` is only used in errors).
pub fn parse_rgb(path: &Path, bytes: &[u8]) -> Result<Tensor> {
    let rgb = decode_bytes(path, bytes)?.to_rgb8();
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    let raw = rgb.as_raw();
    let mut data = vec![0f32; 3 * h * w];
    for (i, px) in raw.chunks_exact(3).enumerate() {
        for c in 0..3 {
            data[c * h * w + i] = px[c] as f32 / 255.0;
        }
    }
    Ok(Tensor::from_vec(&[3, h, w], data)?)
}

/// Reads a colour image as interleaved 8-bit RGB: `(height, width, bytes)`.
pub fn read_rgb8(path: &Path) -> Result<(usize, usize, Vec<u8>)> {
    let rgb = decode(path)?.to_rgb8();
    Ok((rgb.height() as usize, rgb.width() as usize, rgb.into_raw()))
}

/// An 8-bit single-channel image (colour images are converted to luma).
#[derive(Debug, Clone, PartialEq)]
pub struct GrayImage {
    pub height: usize,
    pub width: usize,
    /// Row-major, `height · width` values.
    pub data: Vec<u8>,
}

/// Refuses an image file that is cut short where that can be told without
/// decoding it: a JPEG whose marker stream ends before its end-of-image
/// marker ([`jpeg_complete`]). For checks before any work starts.
pub fn check_complete(path: &Path) -> Result<()> {
    let bytes = read_bytes(path)?;
    if bytes.starts_with(&[0xFF, 0xD8]) {
        jpeg_complete(&bytes).map_err(|message| MvsError::Image {
            path: path.to_path_buf(),
            message,
        })?;
    }
    Ok(())
}

/// Whether a JPEG's marker stream reaches its end-of-image marker: the
/// decoder fills a truncated file's missing rows with grey and returns Ok,
/// so a cut-off photograph would otherwise reach the network silently.
/// Walks the segments by their lengths (so an EXIF thumbnail inside APP1 is
/// skipped) and each scan's entropy-coded data up to the next marker (`FF`
/// followed by anything but a stuffed `00` or a restart `D0`–`D7`); bytes
/// after EOI are ignored. The error says where the stream ends.
pub fn jpeg_complete(bytes: &[u8]) -> std::result::Result<(), String> {
    let truncated = |at: usize, inside: &str| {
        Err(format!(
            "truncated JPEG: the file ends at byte {} inside {inside}, before the \
             end-of-image marker (FF D9)",
            at
        ))
    };
    let mut i = 2; // after SOI
    loop {
        // Fill bytes (FF FF ...) may precede a marker.
        while i < bytes.len() && bytes[i] == 0xFF && bytes.get(i + 1) == Some(&0xFF) {
            i += 1;
        }
        let (Some(&0xFF), Some(&marker)) = (bytes.get(i), bytes.get(i + 1)) else {
            return match bytes.get(i) {
                None => truncated(bytes.len(), "the marker stream"),
                Some(b) => Err(format!(
                    "corrupt JPEG: expected a marker (FF xx) at byte {i}, got {b:02X}"
                )),
            };
        };
        i += 2;
        match marker {
            0xD9 => return Ok(()),
            // Standalone markers: no length.
            0x01 | 0xD0..=0xD7 => continue,
            _ => {}
        }
        let (Some(&hi), Some(&lo)) = (bytes.get(i), bytes.get(i + 1)) else {
            return truncated(
                bytes.len(),
                &format!("the header of segment FF {marker:02X}"),
            );
        };
        let length = usize::from(hi) << 8 | usize::from(lo);
        if length < 2 {
            return Err(format!(
                "corrupt JPEG: segment FF {marker:02X} at byte {} has length {length}",
                i - 2
            ));
        }
        if i + length > bytes.len() {
            return truncated(bytes.len(), &format!("segment FF {marker:02X}"));
        }
        i += length;
        if marker == 0xDA {
            // Entropy-coded data of the scan, up to the next real marker.
            loop {
                match (bytes.get(i), bytes.get(i + 1)) {
                    (Some(&0xFF), Some(&next))
                        if next != 0x00 && !(0xD0..=0xD7).contains(&next) =>
                    {
                        break
                    }
                    (Some(_), Some(_)) => i += 1,
                    _ => return truncated(bytes.len(), "the compressed image data"),
                }
            }
        }
    }
}

/// Reads an image as 8-bit grey (e.g. DTU `depth_visual` masks).
pub fn read_gray(path: &Path) -> Result<GrayImage> {
    let luma = decode(path)?.to_luma8();
    Ok(GrayImage {
        height: luma.height() as usize,
        width: luma.width() as usize,
        data: luma.into_raw(),
    })
}

/// Encoding chosen from the file extension: `.png`, or `.jpg` / `.jpeg`
/// (JPEG quality 95, the encoder default of the reference, SPEC §8.4).
fn encode(
    path: &Path,
    width: u32,
    height: u32,
    raw: &[u8],
    color: ExtendedColorType,
) -> Result<Vec<u8>> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
        .unwrap_or_default();
    let mut out = Vec::new();
    let image_err = |e: image::ImageError| MvsError::Image {
        path: path.to_path_buf(),
        message: format!("cannot encode: {e}"),
    };
    match ext.as_str() {
        "png" => image::codecs::png::PngEncoder::new(&mut out)
            .write_image(raw, width, height, color)
            .map_err(image_err)?,
        "jpg" | "jpeg" => image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 95)
            .write_image(raw, width, height, color)
            .map_err(image_err)?,
        _ => {
            return Err(MvsError::invalid(
                "path",
                format!(
                    "{}: expected a .png, .jpg or .jpeg extension",
                    path.display()
                ),
            ))
        }
    }
    Ok(out)
}

/// Writes interleaved 8-bit RGB (`height · width · 3` bytes) as PNG or JPEG.
pub fn write_rgb8(path: &Path, height: usize, width: usize, rgb: &[u8]) -> Result<()> {
    if rgb.len() != height * width * 3 {
        return Err(MvsError::invalid(
            "rgb",
            format!("{} bytes for a {height} x {width} RGB image", rgb.len()),
        ));
    }
    let bytes = encode(
        path,
        width as u32,
        height as u32,
        rgb,
        ExtendedColorType::Rgb8,
    )?;
    write_atomic(path, &bytes)
}

/// Writes a `[3, H, W]` image in `[0, 1]` as `clip(v · 255, 0, 255)`
/// truncated to 8 bits (SPEC §8.4), PNG or JPEG by extension.
pub fn write_rgb(path: &Path, image: &Tensor) -> Result<()> {
    let (h, w) = match image.shape() {
        &[3, h, w] => (h, w),
        other => {
            return Err(MvsError::invalid(
                "image",
                format!("expected a [3, H, W] image, got shape {other:?}"),
            ))
        }
    };
    let data = image.data();
    let mut rgb = vec![0u8; 3 * h * w];
    for i in 0..h * w {
        for c in 0..3 {
            // `as u8` saturates and maps NaN to 0; the clip makes that explicit.
            rgb[3 * i + c] = (data[c * h * w + i] * 255.0).clamp(0.0, 255.0) as u8;
        }
    }
    write_rgb8(path, h, w, &rgb)
}

/// Writes an 8-bit grey image (SPEC §10.4 masks: 255 = true, 0 = false).
pub fn write_gray(path: &Path, image: &GrayImage) -> Result<()> {
    if image.data.len() != image.height * image.width {
        return Err(MvsError::invalid(
            "image",
            format!(
                "{} bytes for a {} x {} grey image",
                image.data.len(),
                image.height,
                image.width
            ),
        ));
    }
    let bytes = encode(
        path,
        image.width as u32,
        image.height as u32,
        &image.data,
        ExtendedColorType::L8,
    )?;
    write_atomic(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 48 × 40 JPEG of a gradient, with an EXIF-like APP1 segment that
    /// holds a stray EOI (a thumbnail's) before the image.
    fn jpeg() -> Vec<u8> {
        let (w, h) = (40u32, 48u32);
        let rgb: Vec<u8> = (0..w * h * 3).map(|i| (i % 251) as u8).collect();
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
            .write_image(&rgb, w, h, ExtendedColorType::Rgb8)
            .unwrap();
        let app1 = [0xFF, 0xE1, 0x00, 0x08, 0xFF, 0xD8, 0xFF, 0xD9, 0x00, 0x00];
        [&out[..2], &app1[..], &out[2..]].concat()
    }

    #[test]
    fn a_complete_jpeg_passes_and_every_truncation_is_refused() {
        let full = jpeg();
        assert_eq!(jpeg_complete(&full), Ok(()));
        let mut trailing = full.clone();
        trailing.extend_from_slice(b"appended after EOI");
        assert_eq!(jpeg_complete(&trailing), Ok(()));
        for cut in 2..full.len() - 1 {
            let e = jpeg_complete(&full[..cut]).unwrap_err();
            assert!(
                e.starts_with("truncated JPEG") || e.starts_with("corrupt JPEG"),
                "{cut}: {e}"
            );
        }
        let cut = &full[..full.len() * 2 / 3];
        let e = decode_with_budget(Path::new("images/00000001.jpg"), cut, 1 << 20)
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("images/00000001.jpg") && e.contains("truncated JPEG"),
            "{e}"
        );
        let image = decode_with_budget(Path::new("x.jpg"), &full, 1 << 20).unwrap();
        assert_eq!((image.width(), image.height()), (40, 48));
    }
}

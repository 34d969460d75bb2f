//! A reader of *stored* (uncompressed) zip archives, the container
//! `torch.save` writes since PyTorch 1.6 (PKWARE APPNOTE 6.3, the subset used).
//!
//! ```text
//! [local header 30 B + name + extra][data] …   one per entry
//! [central directory: 46 B + name + extra + comment per entry]
//! [zip64 end record + locator]                  only when a field overflows
//! [end of central directory 22 B + comment]
//! ```
//!
//! The central directory is authoritative: torch writes its local headers with
//! a data descriptor (flag bit 3), so their size fields may be zero. Only
//! method 0 (stored) is accepted — torch never compresses — and every entry's
//! CRC-32 is checked when it is read. Every offset and length read from the
//! file is checked against the file size before it is used, so a truncated or
//! hostile archive gives an error, never a panic or a huge allocation.

use crate::error::{LayersError, Result};
use std::path::{Path, PathBuf};

/// One stored entry: its name and where its bytes are.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ZipEntry {
    pub name: String,
    /// Byte offset of the data in the archive.
    pub data_offset: usize,
    pub size: usize,
    pub crc32: u32,
}

/// An archive held in memory with its entry list.
#[derive(Debug)]
pub struct ZipArchive {
    path: PathBuf,
    bytes: Vec<u8>,
    entries: Vec<ZipEntry>,
}

const EOCD_SIG: u32 = 0x0605_4b50;
const ZIP64_LOCATOR_SIG: u32 = 0x0706_4b50;
const ZIP64_EOCD_SIG: u32 = 0x0606_4b50;
const CENTRAL_SIG: u32 = 0x0201_4b50;
const LOCAL_SIG: u32 = 0x0403_4b50;

/// Little-endian field reads with bounds checks; errors name the structure.
struct Cursor<'a> {
    path: &'a Path,
    bytes: &'a [u8],
}

impl Cursor<'_> {
    fn slice(&self, at: usize, len: usize, what: &str) -> Result<&[u8]> {
        at.checked_add(len)
            .and_then(|end| self.bytes.get(at..end))
            .ok_or_else(|| {
                LayersError::parse(
                    self.path,
                    format!("byte {at}"),
                    format!(
                        "{what} needs {len} bytes but the file has {} (truncated or not a zip archive)",
                        self.bytes.len()
                    ),
                )
            })
    }
    fn u16(&self, at: usize, what: &str) -> Result<u16> {
        let b = self.slice(at, 2, what)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }
    fn u32(&self, at: usize, what: &str) -> Result<u32> {
        let b = self.slice(at, 4, what)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn u64(&self, at: usize, what: &str) -> Result<u64> {
        let b = self.slice(at, 8, what)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }
}

impl ZipArchive {
    /// Reads `path` and its central directory.
    pub fn open(path: &Path) -> Result<Self> {
        let bytes = crate::read_file(path).map_err(|e| LayersError::io(path, "reading", e))?;
        Self::from_bytes(path, bytes)
    }

    /// Parses an archive held in memory (`path` is only used in errors).
    pub fn from_bytes(path: &Path, bytes: Vec<u8>) -> Result<Self> {
        let entries = parse_directory(path, &bytes)?;
        Ok(ZipArchive {
            path: path.to_path_buf(),
            bytes,
            entries,
        })
    }

    /// The entries in central-directory order.
    pub fn entries(&self) -> &[ZipEntry] {
        &self.entries
    }

    /// The entry called `name`.
    pub fn entry(&self, name: &str) -> Option<&ZipEntry> {
        self.entries.iter().find(|e| e.name == name)
    }

    /// The bytes of `entry`, after checking its CRC-32.
    pub fn data(&self, entry: &ZipEntry) -> Result<&[u8]> {
        // Offsets were checked against the file size when the directory was read.
        let data = &self.bytes[entry.data_offset..entry.data_offset + entry.size];
        let crc = crc32(data);
        if crc != entry.crc32 {
            return Err(LayersError::parse(
                &self.path,
                format!("entry {}", entry.name),
                format!(
                    "CRC-32 {crc:08x} of the stored bytes differs from the directory's {:08x} (corrupt file)",
                    entry.crc32
                ),
            ));
        }
        Ok(data)
    }
}

fn parse_directory(path: &Path, bytes: &[u8]) -> Result<Vec<ZipEntry>> {
    let c = Cursor { path, bytes };
    if bytes.len() < 22 {
        return Err(LayersError::parse(
            path,
            "end of file",
            format!(
                "a zip archive ends with a 22-byte directory record; the file has {} bytes",
                bytes.len()
            ),
        ));
    }
    // The end record sits in the last 22 + 65535 (maximal comment) bytes.
    let lowest = bytes.len().saturating_sub(22 + 0xffff);
    let eocd = (lowest..=bytes.len() - 22)
        .rev()
        .find(|&i| bytes[i..i + 4] == EOCD_SIG.to_le_bytes())
        .ok_or_else(|| {
            LayersError::parse(
                path,
                "end of file",
                "no zip end-of-central-directory record (not a zip archive, or truncated)",
            )
        })?;
    let mut count = c.u16(eocd + 10, "the entry count")? as u64;
    let mut dir_size = c.u32(eocd + 12, "the directory size")? as u64;
    let mut dir_offset = c.u32(eocd + 16, "the directory offset")? as u64;
    if count == 0xffff || dir_size == 0xffff_ffff || dir_offset == 0xffff_ffff {
        // Zip64: the locator precedes the end record and points at the zip64 end record.
        let loc = eocd.checked_sub(20).ok_or_else(|| {
            LayersError::parse(path, "end of file", "zip64 fields without a zip64 locator")
        })?;
        if c.u32(loc, "the zip64 locator")? != ZIP64_LOCATOR_SIG {
            return Err(LayersError::parse(
                path,
                format!("byte {loc}"),
                "expected the zip64 end-of-directory locator",
            ));
        }
        let rec = usize::try_from(c.u64(loc + 8, "the zip64 record offset")?).unwrap_or(usize::MAX);
        if c.u32(rec, "the zip64 end record")? != ZIP64_EOCD_SIG {
            return Err(LayersError::parse(
                path,
                format!("byte {rec}"),
                "expected the zip64 end-of-directory record",
            ));
        }
        count = c.u64(rec + 32, "the zip64 entry count")?;
        dir_size = c.u64(rec + 40, "the zip64 directory size")?;
        dir_offset = c.u64(rec + 48, "the zip64 directory offset")?;
    }
    let dir_offset = usize::try_from(dir_offset).unwrap_or(usize::MAX);
    let dir_size = usize::try_from(dir_size).unwrap_or(usize::MAX);
    c.slice(dir_offset, dir_size, "the central directory")?;
    // Each directory record is at least 46 bytes: this bounds the count.
    if count > (dir_size / 46) as u64 {
        return Err(LayersError::parse(
            path,
            "end of central directory",
            format!("{count} entries cannot fit in a {dir_size}-byte directory"),
        ));
    }
    let mut entries = Vec::with_capacity(count as usize);
    let mut at = dir_offset;
    for k in 0..count {
        let what = format!("central directory record {k}");
        if c.u32(at, &what)? != CENTRAL_SIG {
            return Err(LayersError::parse(
                path,
                format!("byte {at}"),
                format!("expected {what} (signature PK\\1\\2)"),
            ));
        }
        let flags = c.u16(at + 8, &what)?;
        let method = c.u16(at + 10, &what)?;
        let crc32 = c.u32(at + 16, &what)?;
        let mut compressed = c.u32(at + 20, &what)? as u64;
        let mut size = c.u32(at + 24, &what)? as u64;
        let name_len = c.u16(at + 28, &what)? as usize;
        let extra_len = c.u16(at + 30, &what)? as usize;
        let comment_len = c.u16(at + 32, &what)? as usize;
        let mut local = c.u32(at + 42, &what)? as u64;
        let name_bytes = c.slice(at + 46, name_len, &what)?;
        let name = String::from_utf8_lossy(name_bytes).into_owned();
        // Zip64 extra field (id 1): the 64-bit values of the fields that overflowed, in order.
        let extra = c.slice(at + 46 + name_len, extra_len, &what)?;
        let mut e = 0;
        while e + 4 <= extra.len() {
            let id = u16::from_le_bytes([extra[e], extra[e + 1]]);
            let len = u16::from_le_bytes([extra[e + 2], extra[e + 3]]) as usize;
            let body = extra.get(e + 4..e + 4 + len).unwrap_or(&[]);
            if id == 1 {
                let mut fields = body.chunks_exact(8).map(|b| {
                    let mut a = [0u8; 8];
                    a.copy_from_slice(b);
                    u64::from_le_bytes(a)
                });
                if size == 0xffff_ffff {
                    size = fields.next().unwrap_or(size);
                }
                if compressed == 0xffff_ffff {
                    compressed = fields.next().unwrap_or(compressed);
                }
                if local == 0xffff_ffff {
                    local = fields.next().unwrap_or(local);
                }
            }
            e += 4 + len;
        }
        if flags & 1 != 0 {
            return Err(LayersError::parse(
                path,
                format!("entry {name}"),
                "the entry is encrypted; torch.save archives are not",
            ));
        }
        if method != 0 || compressed != size {
            return Err(LayersError::parse(
                path,
                format!("entry {name}"),
                format!(
                    "compression method {method} ({compressed} -> {size} bytes): only stored \
                     entries (method 0) are read, which is what torch.save writes"
                ),
            ));
        }
        let local = usize::try_from(local).unwrap_or(usize::MAX);
        let lwhat = format!("the local header of entry {name}");
        if c.u32(local, &lwhat)? != LOCAL_SIG {
            return Err(LayersError::parse(
                path,
                format!("byte {local}"),
                format!("expected {lwhat} (signature PK\\3\\4)"),
            ));
        }
        let lname = c.u16(local + 26, &lwhat)? as usize;
        let lextra = c.u16(local + 28, &lwhat)? as usize;
        let data_offset = local + 30 + lname + lextra;
        let size = usize::try_from(size).unwrap_or(usize::MAX);
        c.slice(data_offset, size, &format!("the data of entry {name}"))?;
        entries.push(ZipEntry {
            name,
            data_offset,
            size,
            crc32,
        });
        at += 46 + name_len + extra_len + comment_len;
    }
    Ok(entries)
}

/// CRC-32 (IEEE 802.3, reflected polynomial 0xEDB88320), as zip stores it.
pub fn crc32(bytes: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut table = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut c = i as u32;
            let mut k = 0;
            while k < 8 {
                c = if c & 1 != 0 {
                    0xedb8_8320 ^ (c >> 1)
                } else {
                    c >> 1
                };
                k += 1;
            }
            table[i] = c;
            i += 1;
        }
        table
    };
    let mut crc = 0xffff_ffffu32;
    for &b in bytes {
        crc = TABLE[((crc ^ b as u32) & 0xff) as usize] ^ (crc >> 8);
    }
    !crc
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32_of_the_check_string() {
        assert_eq!(crc32(b"123456789"), 0xcbf4_3926);
        assert_eq!(crc32(b""), 0);
    }

    #[test]
    fn garbage_and_truncation_are_errors() {
        let p = Path::new("x.ckpt");
        assert!(ZipArchive::from_bytes(p, vec![]).is_err());
        assert!(ZipArchive::from_bytes(p, vec![0u8; 100]).is_err());
        // An end record claiming a directory beyond the file.
        let mut b = vec![0u8; 22];
        b[..4].copy_from_slice(&EOCD_SIG.to_le_bytes());
        b[10] = 3;
        b[12] = 200;
        let e = ZipArchive::from_bytes(p, b).unwrap_err().to_string();
        assert!(e.contains("central directory"), "{e}");
    }
}

//! PLY point clouds: xyz + optional rgb (SPEC §10.5).
//!
//! Writers produce exactly the §10.5 header (binary little-endian, or the
//! same properties as ASCII). The reader accepts `ascii`,
//! `binary_little_endian` and `binary_big_endian`, any scalar property types,
//! extra vertex properties (normals, …) and other elements, provided no
//! element with a list property precedes `vertex`.

use super::cam::shorten;
use super::{read_bytes, write_atomic};
use crate::error::{MvsError, Result};
use std::path::Path;

/// Points with one colour each (`colors` is empty if the file had none).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PointCloud {
    pub points: Vec<[f32; 3]>,
    pub colors: Vec<[u8; 3]>,
}

/// PLY body encoding.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlyFormat {
    Ascii,
    BinaryLittleEndian,
    BinaryBigEndian,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn from_name(name: &str) -> Option<Scalar> {
        Some(match name {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    /// Decodes one value from exactly `size()` bytes.
    fn decode(self, b: &[u8], little: bool) -> f64 {
        macro_rules! num {
            ($t:ty, $n:expr) => {{
                let mut raw = [0u8; $n];
                raw.copy_from_slice(b);
                (if little {
                    <$t>::from_le_bytes(raw)
                } else {
                    <$t>::from_be_bytes(raw)
                }) as f64
            }};
        }
        match self {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => num!(i16, 2),
            Scalar::U16 => num!(u16, 2),
            Scalar::I32 => num!(i32, 4),
            Scalar::U32 => num!(u32, 4),
            Scalar::F32 => num!(f32, 4),
            Scalar::F64 => num!(f64, 8),
        }
    }
}

struct Element {
    name: String,
    count: usize,
    /// `(name, type)`; `None` type = a list property.
    properties: Vec<(String, Option<Scalar>)>,
}

/// Reads a PLY file's vertices (x, y, z and, if present, red, green, blue).
pub fn read_ply(path: &Path) -> Result<PointCloud> {
    parse_ply(path, &read_bytes(path)?)
}

/// The vertex count a PLY file's header declares, reading only the header
/// (at most [`MAX_HEADER_BYTES`]): what a command plans its memory with
/// before it loads the cloud ([`read_ply`] then checks the body).
pub fn read_ply_vertex_count(path: &Path) -> Result<usize> {
    use std::io::Read;
    let file = std::fs::File::open(path).map_err(|e| MvsError::io(path, "opening", e))?;
    let mut head = Vec::new();
    file.take(MAX_HEADER_BYTES as u64)
        .read_to_end(&mut head)
        .map_err(|e| MvsError::io(path, "reading", e))?;
    let header = read_header(path, &head)?;
    header
        .elements
        .iter()
        .find(|e| e.name == "vertex")
        .map(|e| e.count)
        .ok_or_else(|| MvsError::parse(path, "header", "expected an `element vertex <count>`"))
}

/// The longest header [`read_ply_vertex_count`] reads (PLY headers are a
/// few hundred bytes; comments make them longer, not this long).
pub const MAX_HEADER_BYTES: usize = 1 << 16;

/// [`read_ply`] on bytes in memory (`path` is only used in errors).
pub fn parse_ply(path: &Path, bytes: &[u8]) -> Result<PointCloud> {
    let header = read_header(path, bytes)?;
    let vertex_index = header
        .elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| MvsError::parse(path, "header", "expected an `element vertex <count>`"))?;
    let mut body = Body {
        bytes,
        pos: header.body_start,
        line: 0,
        format: header.format,
    };
    skip_elements(path, &mut body, &header.elements[..vertex_index])?;
    let vertex = &header.elements[vertex_index];
    let layout = vertex_layout(path, vertex)?;
    read_vertices(path, &mut body, vertex, &layout)
}

/// What the header says: the body's format, its elements in order, and the
/// byte where the body starts.
struct Header {
    format: PlyFormat,
    elements: Vec<Element>,
    body_start: usize,
}

/// Step 1: the header, lines `ply` … `end_header`.
fn read_header(path: &Path, bytes: &[u8]) -> Result<Header> {
    let mut pos = 0;
    let mut line_no = 0;
    let mut next_line = |pos: &mut usize| -> Result<(usize, String)> {
        line_no += 1;
        let rest = &bytes[*pos..];
        let end = rest.iter().position(|&b| b == b'\n').ok_or_else(|| {
            MvsError::parse(
                path,
                format!("header line {line_no}"),
                "expected a header line ending in a newline (and `end_header`)",
            )
        })?;
        let text = std::str::from_utf8(&rest[..end]).map_err(|_| {
            MvsError::parse(
                path,
                format!("header line {line_no}"),
                "expected ASCII header text",
            )
        })?;
        *pos += end + 1;
        Ok((line_no, text.trim().to_string()))
    };
    let (n, magic) = next_line(&mut pos)?;
    if magic != "ply" {
        return Err(MvsError::parse(
            path,
            format!("header line {n}"),
            format!("expected `ply`, got `{}`", shorten(&magic)),
        ));
    }
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    loop {
        let (n, line) = next_line(&mut pos)?;
        let loc = format!("header line {n}");
        if header_line(path, &loc, &line, &mut format, &mut elements)? {
            break;
        }
    }
    let format =
        format.ok_or_else(|| MvsError::parse(path, "header", "expected a `format` line"))?;
    Ok(Header {
        format,
        elements,
        body_start: pos,
    })
}

/// One header line after `ply`: records a `format`, `element` or `property`;
/// `Ok(true)` at `end_header`.
fn header_line(
    path: &Path,
    loc: &str,
    line: &str,
    format: &mut Option<PlyFormat>,
    elements: &mut Vec<Element>,
) -> Result<bool> {
    let words: Vec<&str> = line.split_whitespace().collect();
    let before_element = || MvsError::parse(path, loc, "expected `element` before `property`");
    match words.as_slice() {
        ["end_header"] => return Ok(true),
        ["comment", ..] | ["obj_info", ..] | [] => {}
        ["format", f, "1.0"] => {
            *format = Some(match *f {
                "ascii" => PlyFormat::Ascii,
                "binary_little_endian" => PlyFormat::BinaryLittleEndian,
                "binary_big_endian" => PlyFormat::BinaryBigEndian,
                other => {
                    return Err(MvsError::parse(
                        path,
                        loc,
                        format!(
                    "expected format ascii, binary_little_endian or binary_big_endian, got `{}`",
                    shorten(other)
                ),
                    ))
                }
            })
        }
        ["element", name, count] => {
            let count = count.parse::<usize>().map_err(|_| {
                MvsError::parse(
                    path,
                    loc,
                    format!("expected an element count, got `{}`", shorten(count)),
                )
            })?;
            elements.push(Element {
                name: name.to_string(),
                count,
                properties: Vec::new(),
            });
        }
        ["property", "list", _, _, name] => elements
            .last_mut()
            .ok_or_else(before_element)?
            .properties
            .push((name.to_string(), None)),
        ["property", ty, name] => {
            let scalar = Scalar::from_name(ty).ok_or_else(|| {
                MvsError::parse(
                    path,
                    loc,
                    format!(
                        "expected a PLY scalar type (uchar, float, …), got `{}`",
                        shorten(ty)
                    ),
                )
            })?;
            elements
                .last_mut()
                .ok_or_else(before_element)?
                .properties
                .push((name.to_string(), Some(scalar)));
        }
        _ => {
            return Err(MvsError::parse(
                path,
                loc,
                format!("expected a PLY header keyword, got `{}`", shorten(line)),
            ))
        }
    }
    Ok(false)
}

/// Step 2: reads past the (scalar-only) elements stored before `vertex`.
fn skip_elements(path: &Path, body: &mut Body<'_>, elements: &[Element]) -> Result<()> {
    for e in elements {
        // Each record takes at least one line or byte (or none, for a
        // property-less element): a count beyond the file size is corrupt.
        if e.count > body.bytes.len() {
            return Err(MvsError::parse(
                path,
                "header",
                format!(
                    "element `{}` of {} records cannot fit in {} bytes",
                    e.name,
                    e.count,
                    body.bytes.len()
                ),
            ));
        }
        if e.properties.iter().any(|(_, t)| t.is_none()) {
            return Err(MvsError::parse(
                path,
                "header",
                format!(
                    "unsupported: element `{}` with a list property before `vertex`",
                    e.name
                ),
            ));
        }
        for _ in 0..e.count {
            body.record(path, &e.properties)?;
        }
    }
    Ok(())
}

/// Where x, y, z (and red, green, blue) sit in a vertex record.
struct VertexLayout {
    xyz: [usize; 3],
    rgb: Option<[usize; 3]>,
}

/// Step 3: the vertex element's layout; scalar properties only, x/y/z
/// required, colours all or none.
fn vertex_layout(path: &Path, vertex: &Element) -> Result<VertexLayout> {
    if vertex.properties.iter().any(|(_, t)| t.is_none()) {
        return Err(MvsError::parse(
            path,
            "header",
            "expected only scalar properties in `vertex`",
        ));
    }
    let find = |name: &str| vertex.properties.iter().position(|(n, _)| n == name);
    let (Some(x), Some(y), Some(z)) = (find("x"), find("y"), find("z")) else {
        return Err(MvsError::parse(
            path,
            "header",
            "expected vertex properties x, y and z",
        ));
    };
    let rgb = match (find("red"), find("green"), find("blue")) {
        (Some(r), Some(g), Some(b)) => Some([r, g, b]),
        (None, None, None) => None,
        _ => {
            return Err(MvsError::parse(
                path,
                "header",
                "expected all of red, green, blue or none",
            ))
        }
    };
    Ok(VertexLayout {
        xyz: [x, y, z],
        rgb,
    })
}

/// Step 4: the vertex records, after checking that their count fits the file.
fn read_vertices(
    path: &Path,
    body: &mut Body<'_>,
    vertex: &Element,
    layout: &VertexLayout,
) -> Result<PointCloud> {
    // Every vertex record takes at least one byte: a larger count cannot fit.
    if vertex.count > body.bytes.len() {
        return Err(MvsError::parse(
            path,
            "header",
            format!(
                "{} vertices cannot fit in a file of {} bytes",
                vertex.count,
                body.bytes.len()
            ),
        ));
    }
    let mut cloud = PointCloud {
        points: Vec::with_capacity(vertex.count),
        colors: Vec::with_capacity(if layout.rgb.is_some() {
            vertex.count
        } else {
            0
        }),
    };
    let [x, y, z] = layout.xyz;
    for _ in 0..vertex.count {
        let values = body.record(path, &vertex.properties)?;
        cloud
            .points
            .push([values[x] as f32, values[y] as f32, values[z] as f32]);
        if let Some(c) = layout.rgb {
            let mut colour = [0u8; 3];
            for (k, &i) in c.iter().enumerate() {
                let v = values[i];
                if !(0.0..=255.0).contains(&v) || v.fract() != 0.0 {
                    return Err(MvsError::parse(
                        path,
                        body.where_(),
                        format!("expected a colour value 0..=255, got {v}"),
                    ));
                }
                colour[k] = v as u8;
            }
            cloud.colors.push(colour);
        }
    }
    Ok(cloud)
}

/// A cursor over the PLY body.
struct Body<'a> {
    bytes: &'a [u8],
    pos: usize,
    /// ASCII records read so far (for messages).
    line: usize,
    format: PlyFormat,
}

impl Body<'_> {
    fn where_(&self) -> String {
        match self.format {
            PlyFormat::Ascii => format!("body line {}", self.line),
            _ => format!("body byte {}", self.pos),
        }
    }

    /// One record of scalar properties, as f64.
    fn record(&mut self, path: &Path, props: &[(String, Option<Scalar>)]) -> Result<Vec<f64>> {
        match self.format {
            PlyFormat::Ascii => {
                self.line += 1;
                let rest = &self.bytes[self.pos..];
                let end = rest.iter().position(|&b| b == b'\n').unwrap_or(rest.len());
                if rest.is_empty() {
                    return Err(MvsError::parse(
                        path,
                        self.where_(),
                        format!("expected {} numbers, got the end of the file", props.len()),
                    ));
                }
                let text = std::str::from_utf8(&rest[..end])
                    .map_err(|_| MvsError::parse(path, self.where_(), "expected ASCII numbers"))?;
                self.pos += (end + 1).min(rest.len());
                let values: Vec<f64> = text
                    .split_whitespace()
                    .map(|t| t.parse::<f64>().ok().filter(|v| v.is_finite()))
                    .collect::<Option<_>>()
                    .ok_or_else(|| {
                        MvsError::parse(path, self.where_(), "expected finite numbers")
                    })?;
                if values.len() != props.len() {
                    return Err(MvsError::parse(
                        path,
                        self.where_(),
                        format!("expected {} numbers, got {}", props.len(), values.len()),
                    ));
                }
                Ok(values)
            }
            PlyFormat::BinaryLittleEndian | PlyFormat::BinaryBigEndian => {
                let little = self.format == PlyFormat::BinaryLittleEndian;
                let size: usize = props.iter().map(|(_, t)| t.map_or(0, Scalar::size)).sum();
                if self.bytes.len() - self.pos < size {
                    return Err(MvsError::parse(
                        path,
                        self.where_(),
                        format!(
                            "expected a {size}-byte record, got {} bytes",
                            self.bytes.len() - self.pos
                        ),
                    ));
                }
                let mut values = Vec::with_capacity(props.len());
                for (_, t) in props {
                    // invariant: list properties are rejected before records are read.
                    let t = t.expect("list properties are rejected before records are read");
                    values.push(t.decode(&self.bytes[self.pos..self.pos + t.size()], little));
                    self.pos += t.size();
                }
                Ok(values)
            }
        }
    }
}

/// Writes a point cloud in the SPEC §10.5 layout (binary little-endian,
/// 15-byte records) or the same properties as ASCII. `colors` must be empty
/// (written as 0 0 0) or as long as `points`.
pub fn write_ply(path: &Path, cloud: &PointCloud, format: PlyFormat) -> Result<()> {
    write_atomic(path, &encode_ply(cloud, format)?)
}

/// The bytes [`write_ply`] writes.
pub fn encode_ply(cloud: &PointCloud, format: PlyFormat) -> Result<Vec<u8>> {
    if !cloud.colors.is_empty() && cloud.colors.len() != cloud.points.len() {
        return Err(MvsError::invalid(
            "colors",
            format!(
                "{} colours for {} points",
                cloud.colors.len(),
                cloud.points.len()
            ),
        ));
    }
    let name = match format {
        PlyFormat::Ascii => "ascii",
        PlyFormat::BinaryLittleEndian => "binary_little_endian",
        PlyFormat::BinaryBigEndian => "binary_big_endian",
    };
    let mut out = format!(
        "ply\nformat {name} 1.0\nelement vertex {}\nproperty float x\nproperty float y\n\
         property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        cloud.points.len()
    )
    .into_bytes();
    for (i, p) in cloud.points.iter().enumerate() {
        let c = cloud.colors.get(i).copied().unwrap_or([0, 0, 0]);
        match format {
            PlyFormat::Ascii => out.extend_from_slice(
                format!(
                    "{:?} {:?} {:?} {} {} {}\n",
                    p[0], p[1], p[2], c[0], c[1], c[2]
                )
                .as_bytes(),
            ),
            PlyFormat::BinaryLittleEndian | PlyFormat::BinaryBigEndian => {
                for v in p {
                    out.extend_from_slice(&if format == PlyFormat::BinaryLittleEndian {
                        v.to_le_bytes()
                    } else {
                        v.to_be_bytes()
                    });
                }
                out.extend_from_slice(&c);
            }
        }
    }
    Ok(out)
}

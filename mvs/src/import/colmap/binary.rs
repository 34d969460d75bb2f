//! COLMAP's BIN model files (`cameras.bin`, `images.bin`, `points3D.bin`):
//! little-endian records, every count bounded by the bytes left before
//! anything is allocated; every error names the file and byte offset.

use super::*;

/// A little-endian reader over a whole file; errors name the file, the byte
/// offset and the record.
struct Bin<'a> {
    path: &'a Path,
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Bin<'a> {
    fn new(path: &'a Path, bytes: &'a [u8]) -> Self {
        Bin {
            path,
            bytes,
            pos: 0,
        }
    }

    fn take(&mut self, n: usize, what: &dyn Fn() -> String) -> Result<&'a [u8]> {
        let left = self.bytes.len() - self.pos;
        if n > left {
            return Err(MvsError::parse(
                self.path,
                format!("byte {}", self.pos),
                format!("{} needs {n} bytes, {left} left (truncated file)", what()),
            ));
        }
        let s = &self.bytes[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn arr<const N: usize>(&mut self, what: &dyn Fn() -> String) -> Result<[u8; N]> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N, what)?);
        Ok(a)
    }
    fn u32(&mut self, what: &dyn Fn() -> String) -> Result<u32> {
        Ok(u32::from_le_bytes(self.arr(what)?))
    }
    fn i32(&mut self, what: &dyn Fn() -> String) -> Result<i32> {
        Ok(i32::from_le_bytes(self.arr(what)?))
    }
    fn u64(&mut self, what: &dyn Fn() -> String) -> Result<u64> {
        Ok(u64::from_le_bytes(self.arr(what)?))
    }
    fn f64(&mut self, what: &dyn Fn() -> String) -> Result<f64> {
        let v = f64::from_le_bytes(self.arr(what)?);
        if !v.is_finite() {
            return Err(MvsError::parse(
                self.path,
                format!("byte {}", self.pos - 8),
                format!("{} must be finite, got {v}", what()),
            ));
        }
        Ok(v)
    }
    /// A count of records of at least `min_record` bytes each, bounded by the bytes left.
    fn count(&mut self, min_record: usize, what: &dyn Fn() -> String) -> Result<usize> {
        let at = self.pos;
        let n = self.u64(what)?;
        let left = (self.bytes.len() - self.pos) as u64;
        if n > left / min_record as u64 {
            return Err(MvsError::parse(
                self.path,
                format!("byte {at}"),
                format!(
                    "{} is {n}, but {left} bytes left hold at most {} records of {min_record} bytes (truncated or corrupt file)",
                    what(),
                    left / min_record as u64
                ),
            ));
        }
        Ok(n as usize)
    }
    fn end(&self) -> Result<()> {
        if self.pos != self.bytes.len() {
            return Err(MvsError::parse(
                self.path,
                format!("byte {}", self.pos),
                format!(
                    "{} bytes after the last record",
                    self.bytes.len() - self.pos
                ),
            ));
        }
        Ok(())
    }
}

pub(super) fn read_cameras_binary(path: &Path) -> Result<BTreeMap<u32, Camera>> {
    let bytes = crate::io::read_bytes(path)?;
    let mut b = Bin::new(path, &bytes);
    let n = b.count(24, &|| "the number of cameras".into())?;
    let mut cameras = BTreeMap::new();
    for k in 0..n {
        let at = b.pos;
        let what = move || format!("camera record {k}");
        let id = b.u32(&what)?;
        let model_id = b.i32(&what)?;
        let model = CameraModel::from_id(model_id).ok_or_else(|| {
            let name = usize::try_from(model_id)
                .ok()
                .and_then(|i| MODEL_NAMES.get(i).copied())
                .map(str::to_string)
                .unwrap_or_else(|| format!("id {model_id}"));
            MvsError::parse(
                path,
                format!("byte {at}"),
                format!("camera {id}: {}", unsupported_model(&name)),
            )
        })?;
        let width = b.u64(&what)?;
        let height = b.u64(&what)?;
        let params = (0..model.num_params())
            .map(|_| b.f64(&what))
            .collect::<Result<Vec<_>>>()?;
        let cam = camera_from_parts(path, format!("byte {at}"), id, model, width, height, params)?;
        insert_once(&mut cameras, id, cam, path, format!("byte {at}"), "camera")?;
    }
    b.end()?;
    Ok(cameras)
}

pub(super) fn read_images_binary(path: &Path) -> Result<BTreeMap<u32, Image>> {
    let bytes = crate::io::read_bytes(path)?;
    let mut b = Bin::new(path, &bytes);
    // id 4 + pose 56 + camera 4 + name ≥ 1 + count 8.
    let n = b.count(73, &|| "the number of images".into())?;
    let mut images = BTreeMap::new();
    for k in 0..n {
        let at = b.pos;
        let what = move || format!("image record {k}");
        let id = b.u32(&what)?;
        let mut qvec = [0.0; 4];
        for v in &mut qvec {
            *v = b.f64(&what)?;
        }
        let mut tvec = [0.0; 3];
        for v in &mut tvec {
            *v = b.f64(&what)?;
        }
        let camera_id = b.u32(&what)?;
        let rest = &bytes[b.pos..];
        let len = rest.iter().position(|&c| c == 0).ok_or_else(|| {
            MvsError::parse(
                path,
                format!("byte {}", b.pos),
                format!("image {id}: name without its terminating NUL (truncated file)"),
            )
        })?;
        let name = String::from_utf8(rest[..len].to_vec()).map_err(|_| {
            MvsError::parse(
                path,
                format!("byte {}", b.pos),
                format!("image {id}: the name is not UTF-8"),
            )
        })?;
        b.pos += len + 1;
        if qvec.iter().map(|v| v * v).sum::<f64>() < 1e-12 {
            return Err(MvsError::parse(
                path,
                format!("byte {at}"),
                format!("image {id}: zero quaternion"),
            ));
        }
        let m = b.count(24, &|| format!("the keypoint count of image {id}"))?;
        let mut points2d = Vec::with_capacity(m);
        for _ in 0..m {
            let x = b.f64(&what)?;
            let y = b.f64(&what)?;
            let pid = b.u64(&what)?;
            points2d.push(Point2D {
                x,
                y,
                point3d_id: (pid != u64::MAX).then_some(pid),
            });
        }
        let image = Image {
            id,
            qvec,
            tvec,
            camera_id,
            name,
            points2d,
        };
        insert_once(&mut images, id, image, path, format!("byte {at}"), "image")?;
    }
    b.end()?;
    Ok(images)
}

pub(super) fn read_points_binary(path: &Path) -> Result<BTreeMap<u64, Point3D>> {
    let bytes = crate::io::read_bytes(path)?;
    let mut b = Bin::new(path, &bytes);
    // id 8 + xyz 24 + rgb 3 + error 8 + track length 8.
    let n = b.count(51, &|| "the number of points".into())?;
    let mut points = BTreeMap::new();
    for k in 0..n {
        let at = b.pos;
        let what = move || format!("point record {k}");
        let id = b.u64(&what)?;
        let mut xyz = [0.0; 3];
        for v in &mut xyz {
            *v = b.f64(&what)?;
        }
        let rgb = b.arr::<3>(&what)?;
        let error = f64::from_le_bytes(b.arr(&what)?);
        let len = b.count(8, &|| format!("the track length of point {id}"))?;
        let mut track = Vec::with_capacity(len);
        for _ in 0..len {
            track.push((b.u32(&what)?, b.u32(&what)?));
        }
        let point = Point3D {
            id,
            xyz,
            rgb,
            error,
            track,
        };
        insert_once(&mut points, id, point, path, format!("byte {at}"), "point")?;
    }
    b.end()?;
    Ok(points)
}

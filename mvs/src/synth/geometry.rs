//! Ray casting in f64: planes, discs, spheres, oriented boxes, capped
//! cylinders and cones (analytic quadrics), tori (sphere tracing of the
//! exact signed distance, refined by Newton steps to ~1e-12 relative) and
//! height-field terrain (a triangle mesh on a regular grid, traversed cell
//! by cell with a 2-D DDA, so its depth is exact for the mesh).

use crate::io::cam::CamFile;
use nalgebra::{Matrix3, Vector3};

/// A ray `o + t·d`. `d` need not be unit length: with `d`'s camera-z
/// component 1 the hit parameter `t` is the depth along the optical axis.
#[derive(Debug, Clone, Copy)]
pub struct Ray {
    pub origin: Vector3<f64>,
    pub dir: Vector3<f64>,
}

/// The ray through pixel `(u, v)` (pixel centres at integers) of `camera`
/// with intrinsics `k` (the camera's own, or a finer grid's); its direction
/// has camera-z component 1, so the hit parameter is the depth.
pub fn camera_ray(camera: &CamFile, k: &Matrix3<f64>, u: f64, v: f64) -> Ray {
    // K⁻¹ [u v 1] for K = [fx s cx; 0 fy cy; 0 0 1].
    let y = (v - k[(1, 2)]) / k[(1, 1)];
    let x = (u - k[(0, 2)] - k[(0, 1)] * y) / k[(0, 0)];
    Ray {
        origin: camera.center(),
        dir: camera.rotation().transpose() * Vector3::new(x, y, 1.0),
    }
}

/// A surface of the scene.
#[derive(Debug, Clone, PartialEq)]
pub enum Shape {
    /// All `x` with `n · (x − point) = 0`; `normal` is unit length.
    Plane {
        point: Vector3<f64>,
        normal: Vector3<f64>,
    },
    Sphere {
        center: Vector3<f64>,
        radius: f64,
    },
    /// `|axes · (x − center)|_k ≤ half[k]`; rows of `axes` are the box's
    /// orthonormal local axes.
    Cuboid {
        center: Vector3<f64>,
        axes: Matrix3<f64>,
        half: Vector3<f64>,
    },
    /// The disc `|x − center| ≤ radius` of the plane through `center`
    /// with unit `normal`.
    Disc {
        center: Vector3<f64>,
        normal: Vector3<f64>,
        radius: f64,
    },
    /// A capped cylinder: `|(x − c)·a| ≤ half_height` and distance from
    /// the axis `≤ radius`; `axis` is unit length.
    Cylinder {
        center: Vector3<f64>,
        axis: Vector3<f64>,
        half_height: f64,
        radius: f64,
    },
    /// A cone with a capped base: base centre `base`, unit `axis` towards
    /// the apex at `base + height·axis`, base radius `radius`; at height
    /// `y ∈ [0, height]` its radius is `radius · (1 − y / height)`.
    Cone {
        base: Vector3<f64>,
        axis: Vector3<f64>,
        height: f64,
        radius: f64,
    },
    /// A torus around row 2 of `axes` (rows: orthonormal local frame):
    /// `(√(q_x² + q_y²) − major)² + q_z² = minor²` with `q = axes (x − c)`.
    Torus {
        center: Vector3<f64>,
        axes: Matrix3<f64>,
        major: f64,
        minor: f64,
    },
    /// Terrain: see [`HeightField`].
    Terrain(Box<HeightField>),
}

/// A height field `z = h(x, y)` in a local frame: vertex heights on an
/// `(nx + 1) × (ny + 1)` grid of spacing `cell`, the square cell `(i, j)`
/// split into the triangles `(00, 10, 11)` and `(00, 11, 01)`. World point
/// `x = origin + axesᵀ (x, y, z)`, local `x ∈ [0, nx·cell]`, `y ∈ [0, ny·cell]`.
#[derive(Debug, Clone, PartialEq)]
pub struct HeightField {
    pub origin: Vector3<f64>,
    /// Rows: local x, y and up axes (orthonormal).
    pub axes: Matrix3<f64>,
    pub cell: f64,
    pub nx: usize,
    pub ny: usize,
    /// Row-major `(ny + 1) × (nx + 1)` heights.
    heights: Vec<f64>,
    /// `(min, max)` of `heights`.
    range: (f64, f64),
}

/// Where a ray meets a shape: parameter `t > 0` and the outward unit normal.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    pub t: f64,
    pub normal: Vector3<f64>,
}

/// Smallest accepted hit parameter, relative to nothing: scene units are
/// hundreds, so 1e-9 only excludes the ray origin itself.
const T_MIN: f64 = 1e-9;

impl Shape {
    /// The nearest hit with `t > T_MIN`, if any.
    pub fn intersect(&self, ray: &Ray) -> Option<Hit> {
        match self {
            Shape::Plane { point, normal } => {
                let denom = normal.dot(&ray.dir);
                if denom.abs() < 1e-14 {
                    return None;
                }
                let t = normal.dot(&(point - ray.origin)) / denom;
                (t > T_MIN).then_some(Hit { t, normal: *normal })
            }
            Shape::Sphere { center, radius } => {
                // |o + t d − c|² = r²  →  a t² + 2 b t + c = 0 (half-b form: fewer cancellations)
                let oc = ray.origin - center;
                let a = ray.dir.norm_squared();
                let b = oc.dot(&ray.dir);
                let c = oc.norm_squared() - radius * radius;
                let disc = b * b - a * c;
                if disc < 0.0 {
                    return None;
                }
                let sq = disc.sqrt();
                let near = (-b - sq) / a;
                let t = if near > T_MIN { near } else { (-b + sq) / a };
                (t > T_MIN).then(|| Hit {
                    t,
                    normal: (ray.origin + ray.dir * t - center) / *radius,
                })
            }
            Shape::Cuboid { center, axes, half } => {
                // Slab method in the box frame.
                let o = axes * (ray.origin - center);
                let d = axes * ray.dir;
                let (mut t_near, mut t_far) = (f64::NEG_INFINITY, f64::INFINITY);
                let mut near_axis = (0, 1.0);
                let mut far_axis = (0, 1.0);
                for k in 0..3 {
                    if d[k].abs() < 1e-14 {
                        if o[k].abs() > half[k] {
                            return None;
                        }
                        continue;
                    }
                    let t1 = (-half[k] - o[k]) / d[k];
                    let t2 = (half[k] - o[k]) / d[k];
                    // Entering through the face whose outward normal opposes d.
                    let (t_in, t_out, sign_in) = if t1 < t2 {
                        (t1, t2, -1.0)
                    } else {
                        (t2, t1, 1.0)
                    };
                    if t_in > t_near {
                        t_near = t_in;
                        near_axis = (k, sign_in);
                    }
                    if t_out < t_far {
                        t_far = t_out;
                        far_axis = (k, -sign_in);
                    }
                }
                if t_near > t_far || t_far <= T_MIN {
                    return None;
                }
                let (t, (axis, sign)) = if t_near > T_MIN {
                    (t_near, near_axis)
                } else {
                    (t_far, far_axis)
                };
                let normal = axes.row(axis).transpose() * sign;
                Some(Hit { t, normal })
            }
            Shape::Disc {
                center,
                normal,
                radius,
            } => {
                let denom = normal.dot(&ray.dir);
                if denom.abs() < 1e-14 {
                    return None;
                }
                let t = normal.dot(&(center - ray.origin)) / denom;
                let inside = (ray.origin + ray.dir * t - center).norm_squared() <= radius * radius;
                (t > T_MIN && inside).then_some(Hit { t, normal: *normal })
            }
            Shape::Cylinder {
                center,
                axis,
                half_height,
                radius,
            } => cylinder(ray, center, axis, *half_height, *radius),
            Shape::Cone {
                base,
                axis,
                height,
                radius,
            } => cone(ray, base, axis, *height, *radius),
            Shape::Torus {
                center,
                axes,
                major,
                minor,
            } => torus(ray, center, axes, *major, *minor),
            Shape::Terrain(field) => field.intersect(ray),
        }
    }

    /// A bounding sphere `(centre, radius)`; `None` for the unbounded plane.
    pub fn bounds(&self) -> Option<(Vector3<f64>, f64)> {
        match self {
            Shape::Plane { .. } => None,
            Shape::Sphere { center, radius } => Some((*center, *radius)),
            Shape::Cuboid { center, half, .. } => Some((*center, half.norm())),
            Shape::Disc { center, radius, .. } => Some((*center, *radius)),
            Shape::Cylinder {
                center,
                half_height,
                radius,
                ..
            } => Some((*center, half_height.hypot(*radius))),
            Shape::Cone {
                base,
                axis,
                height,
                radius,
            } => {
                // The sphere around the base-to-apex midpoint covers base rim and apex.
                let mid = base + axis * (height / 2.0);
                Some((mid, (height / 2.0).hypot(*radius)))
            }
            Shape::Torus {
                center,
                major,
                minor,
                ..
            } => Some((*center, major + minor)),
            Shape::Terrain(field) => Some(field.bounds()),
        }
    }
}

/// The parameter interval `[t0, t1]` where `ray` is inside the sphere
/// `(c, r)`, if it meets it at all.
pub fn sphere_span(ray: &Ray, c: &Vector3<f64>, r: f64) -> Option<(f64, f64)> {
    let oc = ray.origin - c;
    let a = ray.dir.norm_squared();
    let b = oc.dot(&ray.dir);
    let cc = oc.norm_squared() - r * r;
    let disc = b * b - a * cc;
    if disc < 0.0 {
        return None;
    }
    let sq = disc.sqrt();
    Some(((-b - sq) / a, (-b + sq) / a))
}

/// Keeps the smaller positive candidate.
fn keep(best: &mut Option<Hit>, t: f64, normal: impl FnOnce() -> Vector3<f64>) {
    if t > T_MIN && best.is_none_or(|b| t < b.t) {
        *best = Some(Hit {
            t,
            normal: normal(),
        });
    }
}

/// Roots of `a t² + 2 b t + c = 0` (half-b form), ascending; the linear
/// case when `a` vanishes.
fn quadratic(a: f64, b: f64, c: f64) -> Vec<f64> {
    if a.abs() < 1e-14 * (b.abs() + c.abs()).max(1e-300) {
        if b.abs() < 1e-300 {
            return Vec::new();
        }
        return vec![-c / (2.0 * b)];
    }
    let disc = b * b - a * c;
    if disc < 0.0 {
        return Vec::new();
    }
    // q = −(b + sign(b)√disc) avoids cancellation; roots q/a and c/q.
    let q = -(b + b.signum() * disc.sqrt());
    let (r1, r2) = if q == 0.0 { (0.0, 0.0) } else { (q / a, c / q) };
    if r1 < r2 {
        vec![r1, r2]
    } else {
        vec![r2, r1]
    }
}

/// Capped cylinder: side `|p⊥ + t d⊥|² = r²` with `|y(t)| ≤ h`, caps
/// `y(t) = ±h` with `|p⊥ + t d⊥| ≤ r`.
fn cylinder(ray: &Ray, c: &Vector3<f64>, a: &Vector3<f64>, h: f64, r: f64) -> Option<Hit> {
    let o = ray.origin - c;
    let (oa, da) = (o.dot(a), ray.dir.dot(a));
    let (op, dp) = (o - a * oa, ray.dir - a * da);
    let mut best = None;
    for t in quadratic(dp.norm_squared(), op.dot(&dp), op.norm_squared() - r * r) {
        if (oa + t * da).abs() <= h {
            keep(&mut best, t, || (op + dp * t) / r);
        }
    }
    if da.abs() > 1e-14 {
        for side in [-1.0, 1.0] {
            let t = (side * h - oa) / da;
            if (op + dp * t).norm_squared() <= r * r {
                keep(&mut best, t, || a * side);
            }
        }
    }
    best
}

/// Capped cone (see [`Shape::Cone`]): with `k = r / H`, `y = (x − b)·a`
/// and `x⊥` the offset from the axis, the side is
/// `|x⊥|² = k² (H − y)²` for `0 ≤ y ≤ H`, the base `y = 0`, `|x⊥| ≤ r`.
fn cone(ray: &Ray, b: &Vector3<f64>, a: &Vector3<f64>, height: f64, r: f64) -> Option<Hit> {
    let o = ray.origin - b;
    let (oa, da) = (o.dot(a), ray.dir.dot(a));
    let (op, dp) = (o - a * oa, ray.dir - a * da);
    let k2 = (r / height) * (r / height);
    let e = height - oa;
    let mut best = None;
    let roots = quadratic(
        dp.norm_squared() - k2 * da * da,
        op.dot(&dp) + k2 * e * da,
        op.norm_squared() - k2 * e * e,
    );
    for t in roots {
        let y = oa + t * da;
        if (0.0..=height).contains(&y) {
            // ∇(|x⊥|² − k² (H − y)²) / 2 = x⊥ + k² (H − y) a.
            keep(&mut best, t, || {
                (op + dp * t + a * (k2 * (height - y))).normalize()
            });
        }
    }
    if da.abs() > 1e-14 {
        let t = -oa / da;
        if (op + dp * t).norm_squared() <= r * r {
            keep(&mut best, t, || -a);
        }
    }
    best
}

/// Signed distance of local point `q` to the torus `(R, r)` around local z.
fn torus_sdf(q: &Vector3<f64>, major: f64, minor: f64) -> f64 {
    (q.x.hypot(q.y) - major).hypot(q.z) - minor
}

/// Torus by sphere tracing: the SDF is an exact distance, so stepping by
/// `sdf / |d|` never crosses the surface; the hit is then polished by
/// Newton steps on the SDF along the ray (derivative `∇sdf · d`).
fn torus(ray: &Ray, c: &Vector3<f64>, axes: &Matrix3<f64>, major: f64, minor: f64) -> Option<Hit> {
    let (t0, t1) = sphere_span(ray, c, major + minor)?;
    if t1 <= T_MIN {
        return None;
    }
    let o = axes * (ray.origin - c);
    let d = axes * ray.dir;
    let dn = d.norm();
    let eps = 1e-7 * minor;
    let mut t = t0.max(T_MIN);
    let mut hit = false;
    for _ in 0..512 {
        let s = torus_sdf(&(o + d * t), major, minor);
        if s < eps {
            hit = true;
            break;
        }
        t += s / dn;
        if t > t1 {
            return None;
        }
    }
    if !hit {
        return None;
    }
    let grad = |q: &Vector3<f64>| {
        let rho = q.x.hypot(q.y).max(1e-300);
        Vector3::new(q.x * (1.0 - major / rho), q.y * (1.0 - major / rho), q.z).normalize()
    };
    for _ in 0..4 {
        let q = o + d * t;
        let slope = grad(&q).dot(&d);
        if slope.abs() < 1e-3 * dn {
            break; // grazing: the traced point is already within eps
        }
        t -= torus_sdf(&q, major, minor) / slope;
    }
    let normal = axes.transpose() * grad(&(o + d * t));
    (t > T_MIN).then_some(Hit { t, normal })
}

/// Möller–Trumbore: `(t, unnormalised normal)` of the triangle `(a, b, c)`.
fn triangle(
    o: &Vector3<f64>,
    d: &Vector3<f64>,
    a: &Vector3<f64>,
    b: &Vector3<f64>,
    c: &Vector3<f64>,
) -> Option<(f64, Vector3<f64>)> {
    let (e1, e2) = (b - a, c - a);
    let p = d.cross(&e2);
    let det = e1.dot(&p);
    if det.abs() < 1e-300 {
        return None;
    }
    let inv = 1.0 / det;
    let s = o - a;
    let u = s.dot(&p) * inv;
    if !(0.0..=1.0).contains(&u) {
        return None;
    }
    let q = s.cross(&e1);
    let v = d.dot(&q) * inv;
    if v < 0.0 || u + v > 1.0 {
        return None;
    }
    Some((e2.dot(&q) * inv, e1.cross(&e2)))
}

impl HeightField {
    /// A height field; `None` unless `heights` has `(nx + 1)(ny + 1)`
    /// finite values, `nx, ny ≥ 1` and `cell > 0`.
    pub fn new(
        origin: Vector3<f64>,
        axes: Matrix3<f64>,
        cell: f64,
        nx: usize,
        ny: usize,
        heights: Vec<f64>,
    ) -> Option<Self> {
        if nx == 0
            || ny == 0
            || cell.is_nan()
            || cell <= 0.0
            || heights.len() != (nx + 1) * (ny + 1)
        {
            return None;
        }
        if heights.iter().any(|h| !h.is_finite()) {
            return None;
        }
        let range = heights
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &h| {
                (lo.min(h), hi.max(h))
            });
        Some(HeightField {
            origin,
            axes,
            cell,
            nx,
            ny,
            heights,
            range,
        })
    }

    fn height(&self, i: usize, j: usize) -> f64 {
        self.heights[j * (self.nx + 1) + i]
    }

    fn vertex(&self, i: usize, j: usize) -> Vector3<f64> {
        Vector3::new(
            i as f64 * self.cell,
            j as f64 * self.cell,
            self.height(i, j),
        )
    }

    /// `(min, max)` height.
    pub fn height_range(&self) -> (f64, f64) {
        self.range
    }

    /// The world positions of the vertices on the grid's border.
    pub fn border_points(&self) -> Vec<Vector3<f64>> {
        let mut out = Vec::new();
        for j in 0..=self.ny {
            for i in 0..=self.nx {
                if i == 0 || j == 0 || i == self.nx || j == self.ny {
                    out.push(self.origin + self.axes.transpose() * self.vertex(i, j));
                }
            }
        }
        out
    }

    /// All triangles `(a, b, c)` in local coordinates (for brute-force checks).
    pub fn triangles(&self) -> Vec<[Vector3<f64>; 3]> {
        let mut out = Vec::with_capacity(2 * self.nx * self.ny);
        for j in 0..self.ny {
            for i in 0..self.nx {
                let (v00, v10, v11, v01) = (
                    self.vertex(i, j),
                    self.vertex(i + 1, j),
                    self.vertex(i + 1, j + 1),
                    self.vertex(i, j + 1),
                );
                out.push([v00, v10, v11]);
                out.push([v00, v11, v01]);
            }
        }
        out
    }

    /// Bounding sphere of the local box.
    pub fn bounds(&self) -> (Vector3<f64>, f64) {
        let (lo, hi) = self.height_range();
        let half = Vector3::new(
            self.nx as f64 * self.cell / 2.0,
            self.ny as f64 * self.cell / 2.0,
            (hi - lo) / 2.0,
        );
        let centre = Vector3::new(half.x, half.y, (hi + lo) / 2.0);
        (self.origin + self.axes.transpose() * centre, half.norm())
    }

    /// The two triangles of cell `(i, j)` against the local ray.
    fn cell_hit(
        &self,
        o: &Vector3<f64>,
        d: &Vector3<f64>,
        i: usize,
        j: usize,
    ) -> Option<(f64, Vector3<f64>)> {
        let (v00, v10, v11, v01) = (
            self.vertex(i, j),
            self.vertex(i + 1, j),
            self.vertex(i + 1, j + 1),
            self.vertex(i, j + 1),
        );
        let mut best: Option<(f64, Vector3<f64>)> = None;
        for (a, b, c) in [(&v00, &v10, &v11), (&v00, &v11, &v01)] {
            if let Some((t, n)) = triangle(o, d, a, b, c) {
                if t > T_MIN && best.is_none_or(|(bt, _)| t < bt) {
                    best = Some((t, n));
                }
            }
        }
        best
    }

    /// Nearest hit: clip the ray to the local bounding box, then walk the
    /// cells it crosses in order (Amanatides–Woo); the first cell with a
    /// hit holds the nearest one, as its triangles lie over that cell only.
    pub fn intersect(&self, ray: &Ray) -> Option<Hit> {
        let o = self.axes * (ray.origin - self.origin);
        let d = self.axes * ray.dir;
        let (lo, hi) = self.height_range();
        let (sx, sy) = (self.nx as f64 * self.cell, self.ny as f64 * self.cell);
        let (mut t0, mut t1) = (T_MIN, f64::INFINITY);
        for (k, (a, b)) in [(0.0, sx), (0.0, sy), (lo, hi)].into_iter().enumerate() {
            if d[k].abs() < 1e-300 {
                if o[k] < a || o[k] > b {
                    return None;
                }
                continue;
            }
            let (ta, tb) = ((a - o[k]) / d[k], (b - o[k]) / d[k]);
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
        }
        if t0 > t1 {
            return None;
        }
        let p = o + d * t0;
        let clampi = |v: f64, n: usize| ((v / self.cell).floor().max(0.0) as usize).min(n - 1);
        let (mut i, mut j) = (clampi(p.x, self.nx), clampi(p.y, self.ny));
        let step = |dk: f64| if dk > 0.0 { 1i64 } else { -1 };
        let next = |idx: usize, dk: f64, ok: f64| {
            if dk.abs() < 1e-300 {
                f64::INFINITY
            } else {
                let edge = (idx as f64 + if dk > 0.0 { 1.0 } else { 0.0 }) * self.cell;
                (edge - ok) / dk
            }
        };
        let (mut tx, mut ty) = (next(i, d.x, o.x), next(j, d.y, o.y));
        let (dtx, dty) = (self.cell / d.x.abs(), self.cell / d.y.abs());
        let mut t_in = t0;
        loop {
            // Skip the triangle tests when the ray's height over this cell
            // stays above or below the cell's four vertex heights.
            let t_out = tx.min(ty).min(t1);
            let (za, zb) = (o.z + d.z * t_in, o.z + d.z * t_out);
            let hs = [
                self.height(i, j),
                self.height(i + 1, j),
                self.height(i, j + 1),
                self.height(i + 1, j + 1),
            ];
            let (hlo, hhi) = hs
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &h| {
                    (a.min(h), b.max(h))
                });
            let margin = 1e-9 * self.cell;
            let skip = za.min(zb) > hhi + margin || za.max(zb) < hlo - margin;
            t_in = t_out;
            if skip {
            } else if let Some((t, n)) = self.cell_hit(&o, &d, i, j) {
                let n = self.axes.transpose() * n.normalize();
                return Some(Hit { t, normal: n });
            }
            if tx.min(ty) > t1 {
                return None;
            }
            if tx < ty {
                let ni = i as i64 + step(d.x);
                if ni < 0 || ni >= self.nx as i64 {
                    return None;
                }
                i = ni as usize;
                tx += dtx;
            } else {
                let nj = j as i64 + step(d.y);
                if nj < 0 || nj >= self.ny as i64 {
                    return None;
                }
                j = nj as usize;
                ty += dty;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ray(o: [f64; 3], d: [f64; 3]) -> Ray {
        Ray {
            origin: Vector3::from(o),
            dir: Vector3::from(d),
        }
    }

    #[test]
    fn sphere_and_box_hits_are_where_expected() {
        let s = Shape::Sphere {
            center: Vector3::new(0.0, 0.0, 10.0),
            radius: 2.0,
        };
        let h = s.intersect(&ray([0.0, 0.0, 0.0], [0.0, 0.0, 1.0])).unwrap();
        assert!((h.t - 8.0).abs() < 1e-12 && (h.normal.z + 1.0).abs() < 1e-12);
        let b = Shape::Cuboid {
            center: Vector3::new(0.0, 0.0, 10.0),
            axes: Matrix3::identity(),
            half: Vector3::new(1.0, 1.0, 3.0),
        };
        let h = b.intersect(&ray([0.0, 0.0, 0.0], [0.0, 0.0, 2.0])).unwrap();
        assert!((h.t - 3.5).abs() < 1e-12 && (h.normal.z + 1.0).abs() < 1e-12);
        assert!(b
            .intersect(&ray([5.0, 0.0, 0.0], [0.0, 0.0, 1.0]))
            .is_none());
        let p = Shape::Plane {
            point: Vector3::new(0.0, 0.0, 5.0),
            normal: Vector3::new(0.0, 0.0, -1.0),
        };
        assert!(
            (p.intersect(&ray([0.0, 0.0, 0.0], [0.0, 0.0, 1.0]))
                .unwrap()
                .t
                - 5.0)
                .abs()
                < 1e-12
        );
        assert!(p
            .intersect(&ray([0.0, 0.0, 0.0], [0.0, 0.0, -1.0]))
            .is_none());
    }
}

//! Analytic ray casting in f64: planes, spheres and oriented boxes.

use nalgebra::{Matrix3, Vector3};

/// A ray `o + t·d`. `d` need not be unit length: with `d`'s camera-z
/// component 1 the hit parameter `t` is the depth along the optical axis.
#[derive(Debug, Clone, Copy)]
pub struct Ray {
    pub origin: Vector3<f64>,
    pub dir: Vector3<f64>,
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

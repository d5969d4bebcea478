//! Small vector helpers on `[f32; 3]`, rigid transforms and rotation utilities.
//!
//! Points and directions are `[f32; 3]` (compact, fast to hash and vote with); poses are
//! `nalgebra::Isometry3<f64>` so that composed transforms keep their precision.

use nalgebra::{
    Isometry3, Matrix3, Matrix4, Point3, Rotation3, Translation3, UnitQuaternion, Vector3,
};

/// A 3D point or direction.
pub type Vec3 = [f32; 3];

/// A rigid transform; `T_a_b` maps coordinates in frame b to frame a.
pub type Pose = Isometry3<f64>;

#[inline]
pub fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

#[inline]
pub fn dot(a: Vec3, b: Vec3) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
pub fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

#[inline]
pub fn norm(a: Vec3) -> f32 {
    dot(a, a).sqrt()
}

#[inline]
pub fn dist2(a: Vec3, b: Vec3) -> f32 {
    let d = sub(a, b);
    dot(d, d)
}

/// Unit vector of `a`, or `None` when `a` is (nearly) zero or not finite.
#[inline]
pub fn normalize(a: Vec3) -> Option<Vec3> {
    let n = norm(a);
    if n.is_finite() && n > 1e-12 {
        Some([a[0] / n, a[1] / n, a[2] / n])
    } else {
        None
    }
}

#[inline]
pub fn is_finite(a: Vec3) -> bool {
    a[0].is_finite() && a[1].is_finite() && a[2].is_finite()
}

/// Angle between two vectors in [0, pi], as atan2(|a x b|, a . b): stable near 0 and pi,
/// where acos of a dot product loses all precision.
#[inline]
pub fn angle_between(a: Vec3, b: Vec3) -> f32 {
    norm(cross(a, b)).atan2(dot(a, b))
}

/// Wraps an angle to [-pi, pi).
#[inline]
pub fn wrap_angle(a: f32) -> f32 {
    use std::f32::consts::{PI, TAU};
    let w = (a + PI).rem_euclid(TAU) - PI;
    // rem_euclid can round up to exactly TAU for tiny negative inputs.
    if w >= PI {
        w - TAU
    } else {
        w
    }
}

/// A rotation (f32, row-major) plus translation, applied as `R * p + t`; the fast form of a
/// pose for inner loops.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RigidF32 {
    pub r: [[f32; 3]; 3],
    pub t: Vec3,
}

impl RigidF32 {
    pub fn from_pose(pose: &Pose) -> Self {
        let m = pose.rotation.to_rotation_matrix();
        let m = m.matrix();
        let mut r = [[0f32; 3]; 3];
        for (i, row) in r.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = m[(i, j)] as f32;
            }
        }
        let t = pose.translation.vector;
        RigidF32 {
            r,
            t: [t.x as f32, t.y as f32, t.z as f32],
        }
    }

    #[inline]
    pub fn rotate(&self, p: Vec3) -> Vec3 {
        [dot(self.r[0], p), dot(self.r[1], p), dot(self.r[2], p)]
    }

    #[inline]
    pub fn apply(&self, p: Vec3) -> Vec3 {
        let q = self.rotate(p);
        [q[0] + self.t[0], q[1] + self.t[1], q[2] + self.t[2]]
    }
}

pub fn to_v64(a: Vec3) -> Vector3<f64> {
    Vector3::new(a[0] as f64, a[1] as f64, a[2] as f64)
}

/// The transform T_g_p that moves `p` to the origin and turns the unit direction `u` onto +x
/// (the local frame of point pair features).
pub fn frame_to_x_axis(p: Vec3, u: Vec3) -> Pose {
    let u = to_v64(u).normalize();
    let x = Vector3::x();
    let rot = match Rotation3::rotation_between(&u, &x) {
        Some(r) => r,
        // u is antiparallel to +x: any half turn about an axis orthogonal to x works.
        None => Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::PI),
    };
    let q = UnitQuaternion::from_rotation_matrix(&rot);
    let t = -(q * to_v64(p));
    Isometry3::from_parts(Translation3::from(t), q)
}

/// Pose as a row-major 4x4 matrix.
pub fn pose_to_matrix(pose: &Pose) -> [[f64; 4]; 4] {
    let m: Matrix4<f64> = pose.to_homogeneous();
    let mut out = [[0.0; 4]; 4];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = m[(i, j)];
        }
    }
    out
}

/// Pose from a row-major 4x4 matrix; the rotation block must be orthonormal within `tol`.
pub fn pose_from_matrix(m: &[[f64; 4]; 4], tol: f64) -> Option<Pose> {
    let r = Matrix3::from_fn(|i, j| m[i][j]);
    if !r.iter().all(|v| v.is_finite()) || !(0..3).all(|i| m[i][3].is_finite()) {
        return None;
    }
    let err = (r.transpose() * r - Matrix3::identity()).abs().max();
    if err > tol || r.determinant() < 0.0 || m[3] != [0.0, 0.0, 0.0, 1.0] {
        return None;
    }
    let rot = Rotation3::from_matrix(&r);
    let q = UnitQuaternion::from_rotation_matrix(&rot);
    Some(Isometry3::from_parts(
        Translation3::new(m[0][3], m[1][3], m[2][3]),
        q,
    ))
}

/// Geodesic angle (radians, [0, pi]) of R_a^T R_b: the true rotation difference, not a
/// difference of per-pose angle magnitudes.
pub fn rotation_distance(a: &Pose, b: &Pose) -> f64 {
    a.rotation.angle_to(&b.rotation)
}

/// Distance between the translations of two poses.
pub fn translation_distance(a: &Pose, b: &Pose) -> f64 {
    (a.translation.vector - b.translation.vector).norm()
}

/// Weighted mean of rotations: quaternions sign-aligned to the first one, summed, renormalised.
/// (Summing without sign alignment lets q and -q cancel.) Returns `None` for no weight.
pub fn mean_rotation(
    rotations: &[UnitQuaternion<f64>],
    weights: &[f64],
) -> Option<UnitQuaternion<f64>> {
    let first = rotations.first()?;
    let mut acc = nalgebra::Vector4::zeros();
    for (q, &w) in rotations.iter().zip(weights) {
        let c = q.as_ref().coords;
        let sign = if c.dot(&first.as_ref().coords) < 0.0 {
            -1.0
        } else {
            1.0
        };
        acc += c * (sign * w);
    }
    if acc.norm() < 1e-12 {
        return None;
    }
    Some(UnitQuaternion::from_quaternion(nalgebra::Quaternion::from(
        acc,
    )))
}

/// Applies a pose to a point (f64 in, f32 out).
pub fn transform_point(pose: &Pose, p: Vec3) -> Vec3 {
    let q = pose * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
    [q.x as f32, q.y as f32, q.z as f32]
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f32::consts::PI;

    #[test]
    fn wrap_angle_maps_into_half_open_interval() {
        for k in -5..=5 {
            for &a in &[-PI, -1.0, 0.0, 0.5, PI - 1e-4] {
                let w = wrap_angle(a + k as f32 * 2.0 * PI);
                assert!((-PI..PI).contains(&w), "{a} + {k} tau -> {w}");
                assert!((w - a).abs() < 1e-3 || (w - a).abs() > 2.0 * PI - 1e-3);
            }
        }
        assert_eq!(wrap_angle(PI), -PI);
        assert!((wrap_angle(3.0 * PI / 2.0) + PI / 2.0).abs() < 1e-5);
    }

    #[test]
    fn angle_between_is_exact_near_zero_and_pi() {
        let a = [1.0, 0.0, 0.0];
        let b = [1.0, 1e-4, 0.0];
        assert!((angle_between(a, b) - 1e-4).abs() < 1e-7);
        let c = [-1.0, 1e-4, 0.0];
        assert!((angle_between(a, c) - (PI - 1e-4)).abs() < 1e-6);
    }

    #[test]
    fn frame_turns_direction_onto_x() {
        for u in [
            [0.0, 0.0, 1.0],
            [-1.0, 0.0, 0.0],
            [0.3, -0.4, 0.866],
            [1.0, 0.0, 0.0],
        ] {
            let u = normalize(u).unwrap();
            let p = [1.0, 2.0, 3.0];
            let f = frame_to_x_axis(p, u);
            let o = transform_point(&f, p);
            assert!(norm(o) < 1e-5);
            let d = f.rotation * to_v64(u);
            assert!((d - Vector3::x()).norm() < 1e-6, "{u:?}");
        }
    }

    #[test]
    fn mean_rotation_is_orthonormal_and_sign_aligned() {
        let base = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.0);
        let qs: Vec<_> = (0..8)
            .map(|i| {
                let d = UnitQuaternion::from_euler_angles(0.01 * i as f64, -0.005 * i as f64, 0.0);
                let q = base * d;
                // Half of them with the opposite quaternion sign: same rotation.
                if i % 2 == 0 {
                    q
                } else {
                    UnitQuaternion::new_unchecked(-q.into_inner())
                }
            })
            .collect();
        let w = vec![1.0; qs.len()];
        let m = mean_rotation(&qs, &w).unwrap();
        let r = m.to_rotation_matrix();
        let e = (r.matrix().transpose() * r.matrix() - Matrix3::identity())
            .abs()
            .max();
        assert!(e < 1e-12);
        assert!((r.matrix().determinant() - 1.0).abs() < 1e-12);
        assert!(m.angle_to(&base) < 0.05);
    }

    #[test]
    fn rotation_distance_is_geodesic() {
        let a = Pose::rotation(Vector3::new(0.0, 0.0, 1.0));
        let b = Pose::rotation(Vector3::new(0.0, 0.0, -1.0));
        // Both rotate by 1 rad, the difference between them is 2 rad.
        assert!((rotation_distance(&a, &b) - 2.0).abs() < 1e-9);
    }
}

//! Point pair features (S2S and B2B-TL), their quantisation into hash keys, and the alpha angle.
//!
//! F = (|d|, angle(u_r, d), angle(u_i, d), angle(u_r, u_i)) with d = m_i - m_r, angles in the
//! atan2 form. For boundary points (B2B-TL) u is a tangent *line* without sign; the rule here is
//! sign-invariant angles, min(theta, pi - theta), so a pair and the same pair with either tangent
//! flipped give the same key. The reference frame still depends on the sign of u_r; voting covers
//! both signs (see `voting`), which is equivalent to storing every model pair for both signs.

use crate::geometry::{angle_between, norm, sub, wrap_angle, RigidF32, Vec3};
use std::f32::consts::{FRAC_PI_2, PI, TAU};

/// Which directions a point carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FeatureKind {
    /// Surface points with oriented normals (Drost et al. S2S).
    Surface,
    /// Boundary points with unsigned tangent lines (B2B-TL of PPF-MEAM).
    Boundary,
}

impl FeatureKind {
    pub fn code(self) -> u8 {
        match self {
            FeatureKind::Surface => 0,
            FeatureKind::Boundary => 1,
        }
    }

    pub fn from_code(c: u8) -> Option<Self> {
        match c {
            0 => Some(FeatureKind::Surface),
            1 => Some(FeatureKind::Boundary),
            _ => None,
        }
    }

    /// Reference-frame signs a model point is voted with: 1 for normals, 2 for tangent lines.
    pub fn signs(self) -> usize {
        match self {
            FeatureKind::Surface => 1,
            FeatureKind::Boundary => 2,
        }
    }
}

/// The four raw feature values.
#[inline]
pub fn pair_feature(
    kind: FeatureKind,
    p_r: Vec3,
    u_r: Vec3,
    p_i: Vec3,
    u_i: Vec3,
) -> Option<[f32; 4]> {
    let d = sub(p_i, p_r);
    let len = norm(d);
    if len.is_nan() || len <= 0.0 {
        return None;
    }
    let mut f = [
        len,
        angle_between(u_r, d),
        angle_between(u_i, d),
        angle_between(u_r, u_i),
    ];
    if kind == FeatureKind::Boundary {
        for a in &mut f[1..] {
            *a = a.min(PI - *a);
        }
    }
    Some(f)
}

/// Quantisation of features into keys: distance step d_dist, angle step d_angle.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Quantizer {
    pub d_dist: f32,
    pub d_angle: f32,
    pub dist_bins: u32,
    pub angle_bins: u32,
}

impl Quantizer {
    /// `max_dist` is the largest pair distance that will ever be looked up (the diameter).
    pub fn new(kind: FeatureKind, d_dist: f32, d_angle: f32, max_dist: f32) -> Self {
        let range = if kind == FeatureKind::Boundary {
            FRAC_PI_2
        } else {
            PI
        };
        let angle_bins = ((range / d_angle).ceil() as u32).max(1);
        let dist_bins = ((max_dist / d_dist).floor() as u32 + 1).max(1);
        Quantizer {
            d_dist,
            d_angle,
            dist_bins,
            angle_bins,
        }
    }

    #[inline]
    fn bin(v: f32, step: f32, bins: u32) -> u32 {
        ((v / step) as u32).min(bins - 1)
    }

    /// Key of a feature, or `None` when its distance is beyond the table.
    #[inline]
    pub fn key(&self, f: &[f32; 4]) -> Option<u32> {
        let d = (f[0] / self.d_dist) as u32;
        if d >= self.dist_bins {
            return None;
        }
        let a = self.angle_bins;
        let k = ((d * a + Self::bin(f[1], self.d_angle, a)) * a + Self::bin(f[2], self.d_angle, a))
            * a
            + Self::bin(f[3], self.d_angle, a);
        Some(k)
    }

    /// The feature's own key plus, for every dimension whose value lies within a quarter step of
    /// a bin border, the neighbouring bin on that side (Vidal et al.'s one-sided spreading):
    /// between 1 and 16 keys, written into `out`.
    pub fn spread_keys(&self, f: &[f32; 4], out: &mut Vec<u32>) {
        out.clear();
        let steps = [self.d_dist, self.d_angle, self.d_angle, self.d_angle];
        let limits = [
            self.dist_bins,
            self.angle_bins,
            self.angle_bins,
            self.angle_bins,
        ];
        let mut options = [[0u32; 2]; 4];
        let mut counts = [1usize; 4];
        for k in 0..4 {
            let x = f[k] / steps[k];
            let b = (x as u32).min(limits[k] - 1);
            if k == 0 && (x as u32) >= limits[0] {
                return;
            }
            options[k][0] = b;
            let frac = x - b as f32;
            if frac < 0.25 && b > 0 {
                options[k][1] = b - 1;
                counts[k] = 2;
            } else if frac > 0.75 && b + 1 < limits[k] {
                options[k][1] = b + 1;
                counts[k] = 2;
            }
        }
        let a = self.angle_bins;
        for i0 in 0..counts[0] {
            for i1 in 0..counts[1] {
                for i2 in 0..counts[2] {
                    for i3 in 0..counts[3] {
                        out.push(
                            ((options[0][i0] * a + options[1][i1]) * a + options[2][i2]) * a
                                + options[3][i3],
                        );
                    }
                }
            }
        }
    }
}

/// Alpha of a pair: the rotation about +x that brings the partner, expressed in the reference
/// point's local frame, into the half plane z = 0, y > 0. Wrapped to [-pi, pi).
#[inline]
pub fn alpha(frame: &RigidF32, p_i: Vec3) -> f32 {
    let q = frame.apply(p_i);
    wrap_angle(-q[2].atan2(q[1]))
}

/// Alpha bin of a wrapped angle for `bins` bins over [-pi, pi).
#[inline]
pub fn alpha_bin(a: f32, bins: usize) -> usize {
    let b = ((a + PI) / TAU * bins as f32) as isize;
    b.rem_euclid(bins as isize) as usize
}

/// Alpha bin of an angle `a` in (-3 pi, 3 pi) (a difference of two wrapped angles needs no
/// wrapping first) and where in the bin it lies, from 0 (its lower edge) to 1: the voting
/// inner loop's form of [`alpha_bin`]. Shifted by a full turn so that truncation is the floor
/// (`floor` is a libm call on baseline x86-64) and the bin needs no division.
#[inline]
pub fn alpha_bin_position(a: f32, bins: usize) -> (usize, f32) {
    debug_assert!(a.abs() < 3.0 * PI, "{a}");
    let pos = (a + PI) / TAU * bins as f32 + bins as f32;
    // In [0, 3 bins): truncated as an i32, which takes fewer instructions than a usize.
    let whole = pos as i32;
    (wrap_bin(whole as usize, bins), pos - whole as f32)
}

/// `i` (below 3 `bins`) wrapped into `0..bins`: two subtractions, without branches, instead
/// of a division.
#[inline]
pub(crate) fn wrap_bin(i: usize, bins: usize) -> usize {
    let mut b = i;
    b -= bins * (b >= bins) as usize;
    b -= bins * (b >= bins) as usize;
    b
}

/// Centre of alpha bin `b`.
#[inline]
pub fn alpha_bin_centre(b: usize, bins: usize) -> f32 {
    -PI + (b as f32 + 0.5) * TAU / bins as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{frame_to_x_axis, normalize};

    #[test]
    fn boundary_features_ignore_tangent_signs() {
        let p_r = [0.0, 0.0, 0.0];
        let p_i = [3.0, 1.0, -2.0];
        let u_r = normalize([0.2, 0.9, 0.1]).unwrap();
        let u_i = normalize([-0.5, 0.1, 0.8]).unwrap();
        let neg = |u: Vec3| [-u[0], -u[1], -u[2]];
        let f = pair_feature(FeatureKind::Boundary, p_r, u_r, p_i, u_i).unwrap();
        for (a, b) in [(neg(u_r), u_i), (u_r, neg(u_i)), (neg(u_r), neg(u_i))] {
            let g = pair_feature(FeatureKind::Boundary, p_r, a, p_i, b).unwrap();
            for k in 0..4 {
                assert!((f[k] - g[k]).abs() < 1e-6);
            }
        }
        // Surface features do see the sign.
        let s = pair_feature(FeatureKind::Surface, p_r, u_r, p_i, u_i).unwrap();
        let t = pair_feature(FeatureKind::Surface, p_r, neg(u_r), p_i, u_i).unwrap();
        assert!((s[1] - t[1]).abs() > 0.1);
    }

    #[test]
    fn alpha_is_wrapped_and_puts_partner_in_half_plane() {
        let u = normalize([1.0, 1.0, 0.0]).unwrap();
        let f = RigidF32::from_pose(&frame_to_x_axis([1.0, 0.0, 0.0], u));
        for p in [[0.0, 2.0, 3.0], [4.0, -1.0, -1.0], [1.0, 0.0, -5.0]] {
            let a = alpha(&f, p);
            assert!((-PI..PI).contains(&a));
            let q = f.apply(p);
            let (s, c) = a.sin_cos();
            let y = q[1] * c - q[2] * s;
            let z = q[1] * s + q[2] * c;
            assert!(z.abs() < 1e-4 && y > 0.0, "{a} {y} {z}");
        }
        for b in 0..100 {
            assert_eq!(alpha_bin(alpha_bin_centre(b, 100), 100), b);
        }
        assert_eq!(alpha_bin(-PI, 100), 0);
        assert_eq!(alpha_bin(PI - 1e-6, 100), 99);
    }

    #[test]
    fn spread_keys_contains_own_key() {
        let q = Quantizer::new(FeatureKind::Surface, 1.0, 0.1, 20.0);
        let f = [5.1, 0.52, 1.0, 2.0];
        let mut v = Vec::new();
        q.spread_keys(&f, &mut v);
        assert!(v.contains(&q.key(&f).unwrap()));
        assert!(v.len() >= 2);
    }
}

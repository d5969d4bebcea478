//! Iterative closest point: point-to-point (Kabsch) and point-to-plane (linearised), with
//! kd-tree correspondences and robust rejection.

use crate::error::{invalid, Result};
use crate::features::FeatureKind;
use crate::geometry::{to_v64, Pose, RigidF32, Vec3};
use crate::scene::SceneCloud;
use crate::verify::directions_agree;
use nalgebra::{
    Isometry3, Matrix3, Matrix6, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6,
};
use rayon::prelude::*;

/// Error metric minimised by ICP.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum IcpMethod {
    /// Sum of squared point distances; works with any directions.
    PointToPoint,
    /// Sum of squared distances along the target normals; needs surface normals.
    PointToPlane,
}

/// ICP options.
#[derive(Clone, Debug, PartialEq)]
pub struct IcpParams {
    pub method: IcpMethod,
    /// Iteration cap.
    pub max_iterations: usize,
    /// Correspondences farther apart than this are ignored (model units).
    pub max_correspondence_distance: f32,
    /// Also reject residuals above median + `mad_factor` * 1.4826 * MAD (0 = off).
    pub mad_factor: f32,
    /// Reject pairs whose directions differ by more (cos form, -1 = off); see `directions_agree`.
    pub min_direction_cos: f32,
    /// Stop when an update moves less than this (model units) ...
    pub translation_tolerance: f64,
    /// ... and rotates less than this (radians).
    pub rotation_tolerance: f64,
}

impl Default for IcpParams {
    fn default() -> Self {
        IcpParams {
            method: IcpMethod::PointToPlane,
            max_iterations: 30,
            max_correspondence_distance: 1.0,
            mad_factor: 3.0,
            min_direction_cos: 0.5,
            translation_tolerance: 1e-6,
            rotation_tolerance: 1e-6,
        }
    }
}

/// What ICP ends with.
#[derive(Clone, Debug)]
pub struct IcpResult {
    /// Refined source -> target pose.
    pub pose: Pose,
    /// Inlier correspondences / source points, in [0, 1].
    pub fitness: f32,
    /// Root mean square distance of the inliers (model units).
    pub inlier_rmse: f32,
    pub iterations: usize,
    pub converged: bool,
}

struct Match {
    src: Vec3,
    dst: Vec3,
    normal: Vec3,
    d2: f32,
}

fn correspondences(
    src: &[Vec3],
    src_dirs: &[Vec3],
    kind: FeatureKind,
    target: &SceneCloud,
    pose: &Pose,
    params: &IcpParams,
) -> Vec<Match> {
    let t = RigidF32::from_pose(pose);
    let matches: Vec<Option<Match>> = src
        .par_iter()
        .zip(src_dirs)
        .map(|(&p, &u)| {
            let q = t.apply(p);
            let (j, d2) = target
                .tree
                .nearest_within(q, params.max_correspondence_distance)?;
            if params.min_direction_cos > -1.0
                && !directions_agree(
                    kind,
                    t.rotate(u),
                    target.directions[j],
                    params.min_direction_cos,
                )
            {
                return None;
            }
            Some(Match {
                src: q,
                dst: target.points[j],
                normal: target.directions[j],
                d2,
            })
        })
        .collect();
    let mut m: Vec<Match> = matches.into_iter().flatten().collect();
    if params.mad_factor > 0.0 && m.len() >= 8 {
        // Medians by selection, not sorting: the k-th value is the same whichever way found.
        let mut r: Vec<f32> = m.iter().map(|x| x.d2.sqrt()).collect();
        let mid = r.len() / 2;
        let med = *r.select_nth_unstable_by(mid, f32::total_cmp).1;
        let mut dev: Vec<f32> = r.iter().map(|x| (x - med).abs()).collect();
        let mad = *dev.select_nth_unstable_by(mid, f32::total_cmp).1;
        // The floor keeps an already tight fit from rejecting half of its own inliers.
        let limit =
            (med + params.mad_factor * 1.4826 * mad).max(0.1 * params.max_correspondence_distance);
        m.retain(|x| x.d2.sqrt() <= limit);
    }
    m
}

/// Best rigid motion mapping the matched sources onto their targets (Kabsch, f64).
fn point_to_point_step(m: &[Match]) -> Option<Pose> {
    let n = m.len() as f64;
    let (mut cs, mut cd) = (Vector3::zeros(), Vector3::zeros());
    for x in m {
        cs += to_v64(x.src);
        cd += to_v64(x.dst);
    }
    cs /= n;
    cd /= n;
    let mut h = Matrix3::zeros();
    for x in m {
        h += (to_v64(x.src) - cs) * (to_v64(x.dst) - cd).transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut d = Matrix3::identity();
    if (vt.transpose() * u.transpose()).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    let r = vt.transpose() * d * u.transpose();
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = cd - rot * cs;
    Some(Isometry3::from_parts(Translation3::from(t), rot))
}

/// One Gauss-Newton step of the linearised point-to-plane error.
fn point_to_plane_step(m: &[Match]) -> Option<Pose> {
    let mut a = Matrix6::zeros();
    let mut b = Vector6::zeros();
    for x in m {
        let s = to_v64(x.src);
        let n = to_v64(x.normal);
        let r = (s - to_v64(x.dst)).dot(&n);
        let c = s.cross(&n);
        let j = Vector6::new(c.x, c.y, c.z, n.x, n.y, n.z);
        a += j * j.transpose();
        b -= j * r;
    }
    let x = a.cholesky()?.solve(&b);
    let rot = UnitQuaternion::from_scaled_axis(Vector3::new(x[0], x[1], x[2]));
    Some(Isometry3::from_parts(
        Translation3::new(x[3], x[4], x[5]),
        rot,
    ))
}

/// Refines `init` (source -> target). Source points carry directions of `kind`; point-to-plane
/// needs surface normals on the target.
pub fn icp(
    src: &[Vec3],
    src_dirs: &[Vec3],
    kind: FeatureKind,
    target: &SceneCloud,
    init: &Pose,
    params: &IcpParams,
) -> Result<IcpResult> {
    if src.is_empty() {
        return Err(invalid("source", "needs at least one point, got none"));
    }
    if src_dirs.len() != src.len() {
        return Err(invalid(
            "source_directions",
            "needs one direction per source point",
        ));
    }
    if params.method == IcpMethod::PointToPlane && kind != FeatureKind::Surface {
        return Err(invalid(
            "method",
            "point-to-plane needs surface normals; use point-to-point for boundary points",
        ));
    }
    if !(params.max_correspondence_distance.is_finite() && params.max_correspondence_distance > 0.0)
    {
        return Err(invalid(
            "max_correspondence_distance",
            "must be a positive length",
        ));
    }
    let mut pose = *init;
    let mut iterations = 0;
    let mut converged = false;
    while iterations < params.max_iterations {
        let m = correspondences(src, src_dirs, kind, target, &pose, params);
        if m.len() < 6 {
            break;
        }
        iterations += 1;
        let step = match params.method {
            IcpMethod::PointToPoint => point_to_point_step(&m),
            IcpMethod::PointToPlane => point_to_plane_step(&m),
        };
        let Some(step) = step else { break };
        pose = step * pose;
        if step.translation.vector.norm() < params.translation_tolerance
            && step.rotation.angle() < params.rotation_tolerance
        {
            converged = true;
            break;
        }
    }
    // Fitness counts every correspondence within the distance limit, without MAD rejection.
    let final_params = IcpParams {
        mad_factor: 0.0,
        ..params.clone()
    };
    let m = correspondences(src, src_dirs, kind, target, &pose, &final_params);
    let rmse = if m.is_empty() {
        0.0
    } else {
        (m.iter().map(|x| x.d2 as f64).sum::<f64>() / m.len() as f64).sqrt() as f32
    };
    Ok(IcpResult {
        pose,
        fitness: m.len() as f32 / src.len() as f32,
        inlier_rmse: rmse,
        iterations,
        converged,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{normalize, rotation_distance, transform_point, translation_distance};

    /// A closed wavy surface sample: a sphere with bumps, points and outward normals.
    fn bumpy_sphere() -> (Vec<Vec3>, Vec<Vec3>) {
        let mut p = Vec::new();
        let mut n = Vec::new();
        for i in 0..40 {
            for j in 0..80 {
                let th = (i as f32 + 0.5) / 40.0 * std::f32::consts::PI;
                let ph = j as f32 / 80.0 * std::f32::consts::TAU;
                let r = 50.0 + 4.0 * (3.0 * th).sin() * (2.0 * ph).cos();
                let d = [th.sin() * ph.cos(), th.sin() * ph.sin(), th.cos()];
                p.push([r * d[0], r * d[1], r * d[2]]);
                n.push(d);
            }
        }
        // Normals from the surface itself via kNN PCA, oriented outwards.
        let n2 = crate::pointset::normals_knn(&p, 10, None).unwrap();
        let n: Vec<Vec3> = n2
            .iter()
            .zip(&n)
            .map(|(a, b)| if a[0].is_nan() { *b } else { *a })
            .collect();
        (p, n)
    }

    #[test]
    fn converges_from_ten_degrees_and_five_percent_of_d() {
        let (p, n) = bumpy_sphere();
        let d = 108.0f64;
        let truth = Isometry3::new(
            Vector3::new(10.0, -5.0, 300.0),
            Vector3::new(0.2, 0.4, -0.1),
        );
        let tp: Vec<Vec3> = p.iter().map(|&x| transform_point(&truth, x)).collect();
        let tn: Vec<Vec3> = n
            .iter()
            .map(|&x| {
                normalize(transform_point(
                    &Isometry3::from_parts(Default::default(), truth.rotation),
                    x,
                ))
                .unwrap()
            })
            .collect();
        let target =
            SceneCloud::new(tp, &tn, FeatureKind::Surface, "target", "target_normals").unwrap();
        let axis = Vector3::new(1.0, 2.0, -1.0).normalize();
        let offset = Isometry3::new(
            Vector3::new(
                0.05 * d / 3f64.sqrt(),
                0.05 * d / 3f64.sqrt(),
                0.05 * d / 3f64.sqrt(),
            ),
            axis * 10f64.to_radians(),
        );
        let init = offset * truth;
        for method in [IcpMethod::PointToPoint, IcpMethod::PointToPlane] {
            let params = IcpParams {
                method,
                max_correspondence_distance: 25.0,
                max_iterations: 60,
                ..Default::default()
            };
            let r = icp(&p, &n, FeatureKind::Surface, &target, &init, &params).unwrap();
            assert!(
                rotation_distance(&r.pose, &truth).to_degrees() < 0.2,
                "{method:?}: {}",
                rotation_distance(&r.pose, &truth).to_degrees()
            );
            assert!(translation_distance(&r.pose, &truth) < 0.2, "{method:?}");
            assert!(r.fitness > 0.95);
        }
    }

    #[test]
    fn point_to_plane_refuses_tangents() {
        let (p, n) = bumpy_sphere();
        let target = SceneCloud::new(
            p.clone(),
            &n,
            FeatureKind::Surface,
            "target",
            "target_normals",
        )
        .unwrap();
        assert!(icp(
            &p,
            &n,
            FeatureKind::Boundary,
            &target,
            &Pose::identity(),
            &IcpParams::default()
        )
        .is_err());
    }
}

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
    /// Also stop when the fit has not improved for this many iterations (0 = off): its
    /// energy, the matched squared distances plus the distance limit squared per unmatched
    /// source point, fell by less than 0.1 % of its best. A settled fit can still take
    /// steps above the tolerances (a small turn about a far frame origin is a long shift);
    /// this ends it.
    pub patience: usize,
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
            patience: 0,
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
    icp_within(src, src_dirs, kind, target, init, params, |_| true)
}

/// [`icp`] that stops as soon as a step takes the pose where `allowed` says no (the caller
/// will not take such a pose: iterating on is wasted). The pose returned is then the first
/// one refused.
pub fn icp_within(
    src: &[Vec3],
    src_dirs: &[Vec3],
    kind: FeatureKind,
    target: &SceneCloud,
    init: &Pose,
    params: &IcpParams,
    allowed: impl Fn(&Pose) -> bool,
) -> Result<IcpResult> {
    check_source(src, src_dirs, params)?;
    if params.method == IcpMethod::PointToPlane && kind != FeatureKind::Surface {
        return Err(invalid(
            "method",
            "point-to-plane needs surface normals; use point-to-point for boundary points",
        ));
    }
    let mut pose = *init;
    let mut iterations = 0;
    let mut converged = false;
    let limit2 = (params.max_correspondence_distance as f64).powi(2);
    let (mut best_energy, mut since_best) = (f64::INFINITY, 0);
    while iterations < params.max_iterations {
        let m = correspondences(src, src_dirs, kind, target, &pose, params);
        if m.len() < 6 {
            break;
        }
        if params.patience > 0 {
            let energy =
                m.iter().map(|x| x.d2 as f64).sum::<f64>() + (src.len() - m.len()) as f64 * limit2;
            if energy < best_energy * (1.0 - 1e-3) {
                (best_energy, since_best) = (energy, 0);
            } else {
                since_best += 1;
                if since_best >= params.patience {
                    break;
                }
            }
        }
        iterations += 1;
        let step = match params.method {
            IcpMethod::PointToPoint => point_to_point_step(&m),
            IcpMethod::PointToPlane => point_to_plane_step(&m),
        };
        let Some(step) = step else { break };
        pose = step * pose;
        if !allowed(&pose) {
            break;
        }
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
    let (fitness, rmse) = fit_of(
        &correspondences(src, src_dirs, kind, target, &pose, &final_params),
        src.len(),
    );
    Ok(IcpResult {
        pose,
        fitness,
        inlier_rmse: rmse,
        iterations,
        converged,
    })
}

/// One term of [`joint_icp`]: source points with directions of `kind`, matched onto `target`
/// under `params` (its distance limit, direction check and MAD rejection; its iteration cap
/// and tolerances are not used). A surface term pulls point to plane (along the target
/// normal), a boundary term point to line (across the target tangent: an edge point may
/// slide along its edge, as the sampling of two views of one edge differs).
pub struct IcpTerm<'a> {
    pub src: &'a [Vec3],
    pub src_dirs: &'a [Vec3],
    pub kind: FeatureKind,
    pub target: &'a SceneCloud,
    pub params: &'a IcpParams,
}

/// When [`joint_icp`] stops: after `max_iterations`, or once a step moves less than
/// `translation_tolerance` (model units) and turns less than `rotation_tolerance` (radians).
#[derive(Clone, Debug, PartialEq)]
pub struct Convergence {
    pub max_iterations: usize,
    pub translation_tolerance: f64,
    pub rotation_tolerance: f64,
}

/// What [`joint_icp`] ends with.
#[derive(Clone, Debug)]
pub struct JointIcpResult {
    pub pose: Pose,
    pub iterations: usize,
    /// Per term: its fitness (matched sources / sources, without MAD rejection) and inlier
    /// RMSE at `pose`.
    pub fits: Vec<(f32, f32)>,
}

/// Unit vectors spanning the plane across the unit vector `u`.
fn across(u: Vector3<f64>) -> [Vector3<f64>; 2] {
    let helper = if u.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let a = u.cross(&helper).normalize();
    [a, u.cross(&a)]
}

/// ICP of several terms at once (a part's surface and its edges): every iteration is one
/// Gauss-Newton step of their summed linearised errors, about the matched sources' centroid
/// (so the rotation does not drag the sensor-far part through the translation). Each term
/// holds what the other leaves free: a plate's surface fixes its tilt and depth, its outline
/// its place and turn in its plane. Alternating ICPs undo each other's steps there and
/// rarely settle. Stops as `stop` says, or as soon as a step takes the pose where `allowed`
/// says no (the pose returned is then the first one refused).
pub fn joint_icp(
    terms: &[IcpTerm],
    init: &Pose,
    stop: &Convergence,
    allowed: impl Fn(&Pose) -> bool,
) -> Result<JointIcpResult> {
    joint_icp_with(
        terms,
        init,
        stop,
        allowed,
        |_: &Pose, _: &mut Vec<LinearRow>| {},
    )
}

/// One more linearised error for [`joint_icp_with`]: the source `point` at the current pose
/// (target frame) should move by `residual` along the unit `direction`; `weight` scales its
/// say against the terms' rows (which weigh 1 each).
#[derive(Clone, Copy, Debug)]
pub struct LinearRow {
    pub point: Vector3<f64>,
    pub direction: Vector3<f64>,
    pub residual: f64,
    pub weight: f64,
}

/// [`joint_icp`] with rows that are not point correspondences added to every step:
/// `extra(pose, rows)` appends them for the current pose (the image's edges, say, which pin
/// a part across its outline in pixels where the sensor's depth is blurred).
pub fn joint_icp_with(
    terms: &[IcpTerm],
    init: &Pose,
    stop: &Convergence,
    allowed: impl Fn(&Pose) -> bool,
    extra: impl Fn(&Pose, &mut Vec<LinearRow>),
) -> Result<JointIcpResult> {
    if terms.is_empty() {
        return Err(invalid("terms", "needs at least one term, got none"));
    }
    for t in terms {
        check_source(t.src, t.src_dirs, t.params)?;
    }
    let mut pose = *init;
    let mut iterations = 0;
    let mut rows: Vec<LinearRow> = Vec::new();
    while iterations < stop.max_iterations {
        let matched: Vec<(FeatureKind, Vec<Match>)> = terms
            .iter()
            .map(|t| {
                let m = correspondences(t.src, t.src_dirs, t.kind, t.target, &pose, t.params);
                (t.kind, m)
            })
            .collect();
        rows.clear();
        extra(&pose, &mut rows);
        let n: usize = matched.iter().map(|(_, m)| m.len()).sum();
        if n + rows.len() < 6 {
            break;
        }
        let c = (matched
            .iter()
            .flat_map(|(_, m)| m.iter().map(|x| to_v64(x.src)))
            .sum::<Vector3<f64>>()
            + rows.iter().map(|r| r.point).sum::<Vector3<f64>>())
            / (n + rows.len()) as f64;
        let mut a = Matrix6::zeros();
        let mut b = Vector6::zeros();
        // One row per constrained direction `e` at a source point `s` (about the centroid):
        // the move `r` it should make along `e`, and its Jacobian [s x e, e] in (small
        // rotation, translation) about the centroid.
        let mut row = |s: &Vector3<f64>, e: &Vector3<f64>, r: f64, w: f64| {
            let se = s.cross(e);
            let j = Vector6::new(se.x, se.y, se.z, e.x, e.y, e.z);
            a += w * j * j.transpose();
            b += w * r * j;
        };
        for (kind, m) in &matched {
            for x in m {
                let (s, d, dir) = (to_v64(x.src) - c, to_v64(x.dst) - c, to_v64(x.normal));
                match kind {
                    FeatureKind::Surface => row(&s, &dir, -(s - d).dot(&dir), 1.0),
                    FeatureKind::Boundary => {
                        for e in across(dir) {
                            row(&s, &e, -(s - d).dot(&e), 1.0);
                        }
                    }
                }
            }
        }
        for r in &rows {
            row(&(r.point - c), &r.direction, r.residual, r.weight);
        }
        let Some(solved) = a.cholesky() else { break };
        iterations += 1;
        let x = solved.solve(&b);
        let rot = UnitQuaternion::from_scaled_axis(Vector3::new(x[0], x[1], x[2]));
        // About the centroid: p -> R (p - c) + c + t.
        let t = Vector3::new(x[3], x[4], x[5]) + c - rot * c;
        let step = Isometry3::from_parts(Translation3::from(t), rot);
        pose = step * pose;
        if !allowed(&pose) {
            break;
        }
        if step.translation.vector.norm() < stop.translation_tolerance
            && step.rotation.angle() < stop.rotation_tolerance
        {
            break;
        }
    }
    let fits = terms
        .iter()
        .map(|t| {
            let all = IcpParams {
                mad_factor: 0.0,
                ..t.params.clone()
            };
            fit_of(
                &correspondences(t.src, t.src_dirs, t.kind, t.target, &pose, &all),
                t.src.len(),
            )
        })
        .collect();
    Ok(JointIcpResult {
        pose,
        iterations,
        fits,
    })
}

/// Source points with one direction each, and a usable correspondence distance.
fn check_source(src: &[Vec3], src_dirs: &[Vec3], params: &IcpParams) -> Result<()> {
    if src.is_empty() {
        return Err(invalid("source", "needs at least one point, got none"));
    }
    if src_dirs.len() != src.len() {
        return Err(invalid(
            "source_directions",
            "needs one direction per source point",
        ));
    }
    if !(params.max_correspondence_distance.is_finite() && params.max_correspondence_distance > 0.0)
    {
        return Err(invalid(
            "max_correspondence_distance",
            "must be a positive length",
        ));
    }
    Ok(())
}

/// Fitness (matches / sources) and RMSE of the matches.
fn fit_of(m: &[Match], sources: usize) -> (f32, f32) {
    let rmse = if m.is_empty() {
        0.0
    } else {
        (m.iter().map(|x| x.d2 as f64).sum::<f64>() / m.len() as f64).sqrt() as f32
    };
    (m.len() as f32 / sources as f32, rmse)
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

    /// A flat 60 x 40 plate: its face (z = 0, normal +z) and its outline with tangents.
    fn plate() -> (Vec<Vec3>, Vec<Vec3>, Vec<Vec3>, Vec<Vec3>) {
        let (mut face, mut up, mut rim, mut along) = (vec![], vec![], vec![], vec![]);
        for i in 0..=30 {
            for j in 0..=20 {
                face.push([-30.0 + 2.0 * i as f32, -20.0 + 2.0 * j as f32, 0.0]);
                up.push([0.0, 0.0, 1.0]);
            }
        }
        for k in 0..=60 {
            for y in [-20.0f32, 20.0] {
                rim.push([-30.0 + k as f32, y, 0.0]);
                along.push([1.0, 0.0, 0.0]);
            }
        }
        for k in 1..40 {
            for x in [-30.0f32, 30.0] {
                rim.push([x, -20.0 + k as f32, 0.0]);
                along.push([0.0, 1.0, 0.0]);
            }
        }
        (face, up, rim, along)
    }

    /// A fit that stops improving ends `patience` iterations later; without patience (and
    /// with no tolerance to meet) the ICP runs to its cap, to no better a fit.
    #[test]
    fn an_icp_whose_fit_stops_improving_stops_with_patience() {
        let (face, up, _, _) = plate();
        // The cloud a little rough: no pose fits it exactly, so the fit stops improving.
        let rough: Vec<Vec3> = face
            .iter()
            .enumerate()
            .map(|(i, p)| [p[0], p[1], 0.3 * (1.7 * i as f32).sin()])
            .collect();
        let target = SceneCloud::new(rough, &up, FeatureKind::Surface, "face", "normals").unwrap();
        let init = Isometry3::new(
            Vector3::new(0.7, -0.4, 3.0),
            Vector3::new(0.05, -0.03, 0.02),
        );
        let run = |patience| {
            let params = IcpParams {
                method: IcpMethod::PointToPoint,
                max_iterations: 80,
                max_correspondence_distance: 8.0,
                translation_tolerance: 0.0,
                rotation_tolerance: 0.0,
                patience,
                ..Default::default()
            };
            icp(&face, &up, FeatureKind::Surface, &target, &init, &params).unwrap()
        };
        let (endless, patient) = (run(0), run(3));
        assert_eq!(endless.iterations, 80);
        assert!(patient.iterations < 30, "{}", patient.iterations);
        assert!(!patient.converged);
        assert!(
            patient.inlier_rmse <= endless.inlier_rmse + 0.05 && patient.fitness >= endless.fitness,
            "{} {} / {} {}",
            patient.inlier_rmse,
            patient.fitness,
            endless.inlier_rmse,
            endless.fitness
        );
    }

    #[test]
    fn joint_icp_fixes_what_the_surface_leaves_free() {
        let (face, up, rim, along) = plate();
        let truth = Isometry3::new(Vector3::new(5.0, -8.0, 400.0), Vector3::new(0.3, -0.2, 0.5));
        let moved = |pts: &[Vec3], dirs: &[Vec3]| -> (Vec<Vec3>, Vec<Vec3>) {
            let r = RigidF32::from_pose(&truth);
            (
                pts.iter().map(|&p| r.apply(p)).collect(),
                dirs.iter().map(|&d| r.rotate(d)).collect(),
            )
        };
        let (fp, fn_) = moved(&face, &up);
        let (rp, rt) = moved(&rim, &along);
        let surface = SceneCloud::new(fp, &fn_, FeatureKind::Surface, "face", "normals").unwrap();
        let boundary = SceneCloud::new(rp, &rt, FeatureKind::Boundary, "rim", "tangents").unwrap();
        // Off in the plate's plane (3 mm, 2 mm, 4 degrees about its normal) and tilted 2 degrees.
        let init = truth
            * Isometry3::new(
                Vector3::new(3.0, 2.0, 0.5),
                Vector3::new(0.035, 0.0, 4f64.to_radians()),
            );
        let fine = IcpParams {
            method: IcpMethod::PointToPlane,
            max_correspondence_distance: 6.0,
            ..Default::default()
        };
        let stop = Convergence {
            max_iterations: 20,
            translation_tolerance: 1e-4,
            rotation_tolerance: 1e-5,
        };
        let terms = [
            IcpTerm {
                src: &face,
                src_dirs: &up,
                kind: FeatureKind::Surface,
                target: &surface,
                params: &fine,
            },
            IcpTerm {
                src: &rim,
                src_dirs: &along,
                kind: FeatureKind::Boundary,
                target: &boundary,
                params: &fine,
            },
        ];
        let j = joint_icp(&terms, &init, &stop, |_| true).unwrap();
        assert!(
            translation_distance(&j.pose, &truth) < 0.05,
            "{}",
            translation_distance(&j.pose, &truth)
        );
        assert!(rotation_distance(&j.pose, &truth).to_degrees() < 0.05);
        assert!(j.fits.iter().all(|f| f.0 > 0.99), "{:?}", j.fits);
        assert!(j.iterations < stop.max_iterations, "{}", j.iterations);
        // The face alone lets the plate slide in its plane: the offset stays.
        let alone = joint_icp(&terms[..1], &init, &stop, |_| true).unwrap();
        assert!(translation_distance(&alone.pose, &truth) > 1.0);
        // A leash that refuses every move stops at the first step.
        let held = joint_icp(&terms, &init, &stop, |_| false).unwrap();
        assert_eq!(held.iterations, 1);
    }

    #[test]
    fn joint_icp_refuses_empty_or_mismatched_terms() {
        let (face, up, _, _) = plate();
        let surface =
            SceneCloud::new(face.clone(), &up, FeatureKind::Surface, "face", "normals").unwrap();
        let params = IcpParams::default();
        let stop = Convergence {
            max_iterations: 5,
            translation_tolerance: 0.0,
            rotation_tolerance: 0.0,
        };
        assert!(joint_icp(&[], &Pose::identity(), &stop, |_| true).is_err());
        let short = [IcpTerm {
            src: &face,
            src_dirs: &up[1..],
            kind: FeatureKind::Surface,
            target: &surface,
            params: &params,
        }];
        assert!(joint_icp(&short, &Pose::identity(), &stop, |_| true).is_err());
        let far = IcpParams {
            max_correspondence_distance: f32::NAN,
            ..Default::default()
        };
        let bad = [IcpTerm {
            src: &face,
            src_dirs: &up,
            kind: FeatureKind::Surface,
            target: &surface,
            params: &far,
        }];
        assert!(joint_icp(&bad, &Pose::identity(), &stop, |_| true).is_err());
    }
}

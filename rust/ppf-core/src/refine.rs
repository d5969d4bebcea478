//! Second stage of PPF-MEAM: each voted pose polished on the part's surface and its outline.
//!
//! Edge points pin a pose down only across their lines; the surface fixes the rest (a slide
//! along a straight edge, a tilt about it), and the outline pins what the surface leaves free
//! (a flat part's pose in its plane). The scene is indexed once and shared by every pose;
//! poses are polished in parallel, each on its own, so the result does not depend on the
//! thread count.

use crate::error::{invalid, Result};
use crate::features::FeatureKind;
use crate::geometry::{dot, rotation_distance, translation_distance, Pose, RigidF32, Vec3};
use crate::icp::{icp_within, joint_icp_with, Convergence, IcpMethod, IcpParams, IcpTerm};
use crate::image_score::ImageTerm;
use crate::model::{check_oriented_points, PpfModel};
use crate::scene::SceneCloud;
use rayon::prelude::*;

/// Fewer scene or model points than this give ICP nothing to hold on to: the step is skipped.
const MIN_POINTS: usize = 10;

/// What a scene offers the second stage: its surface (points with normals) and its boundary
/// points (with tangents), both in the sensor frame, each indexed once. Either may be too
/// small to use (then that step is skipped).
pub struct RefineTargets {
    surface: Option<SceneCloud>,
    boundary: Option<SceneCloud>,
}

impl RefineTargets {
    pub fn new(
        surface_points: Vec<Vec3>,
        surface_normals: &[Vec3],
        boundary_points: Vec<Vec3>,
        boundary_tangents: &[Vec3],
    ) -> Result<Self> {
        let index =
            |points: Vec<Vec3>, dirs: &[Vec3], kind, pname, dname| -> Result<Option<SceneCloud>> {
                // Too few to hold on to: that step is skipped (a mismatch is still refused).
                if points.len() < MIN_POINTS && points.len() == dirs.len() {
                    if !points.is_empty() {
                        // Unused, but still refused when malformed.
                        check_oriented_points(&points, dirs, pname, dname, kind)?;
                    }
                    return Ok(None);
                }
                SceneCloud::new(points, dirs, kind, pname, dname).map(Some)
            };
        Ok(RefineTargets {
            surface: index(
                surface_points,
                surface_normals,
                FeatureKind::Surface,
                "surface_points",
                "surface_normals",
            )?,
            boundary: index(
                boundary_points,
                boundary_tangents,
                FeatureKind::Boundary,
                "boundary_points",
                "boundary_tangents",
            )?,
        })
    }
}

/// Samples of the part's whole surface (model frame) with outward unit normals.
pub struct SurfaceSamples {
    points: Vec<Vec3>,
    normals: Vec<Vec3>,
}

impl SurfaceSamples {
    pub fn new(points: Vec<Vec3>, normals: &[Vec3]) -> Result<Self> {
        let normals = check_oriented_points(
            &points,
            normals,
            "surface_samples",
            "surface_normals",
            FeatureKind::Surface,
        )?;
        Ok(SurfaceSamples { points, normals })
    }
}

/// How a pose is polished (lengths in the model's unit, angles in radians).
#[derive(Clone, Debug, PartialEq)]
pub struct RefineParams {
    /// Rounds of joint surface and boundary ICP.
    pub rounds: usize,
    /// First round only, when `coarse`: point-to-point surface ICP within this distance ...
    pub coarse_distance: f32,
    /// ... then every round point-to-plane within this one.
    pub fine_distance: f32,
    /// Boundary ICP correspondence distance.
    pub boundary_distance: f32,
    /// A step that moves the pose farther than this from its start is not taken ...
    pub max_shift: f64,
    /// ... nor one that turns it more.
    pub max_turn: f64,
    /// Surface ICP uses at most this many of the samples facing the sensor (an even share) ...
    pub max_icp_points: usize,
    /// ... and the point-to-point ICP from far off at most this many of those (None: all).
    pub coarse_icp_points: Option<usize>,
    /// ... and stops once its fit has not improved for this many iterations (0 = off; see
    /// `IcpParams::patience`).
    pub coarse_patience: usize,
    /// Every ICP stops once a step moves less than this ...
    pub translation_tolerance: f64,
    /// ... and turns less than this.
    pub rotation_tolerance: f64,
}

/// A polished pose.
#[derive(Clone, Debug)]
pub struct Refined {
    pub pose: Pose,
    /// Share of the facing surface samples with a scene point within `fine_distance` (0 when
    /// no surface step was taken).
    pub fitness: f32,
    pub rmse: f32,
    /// ICP iterations spent, all steps together.
    pub iterations: usize,
}

impl RefineParams {
    fn check(&self) -> Result<()> {
        for (name, v) in [
            ("coarse_distance", self.coarse_distance),
            ("fine_distance", self.fine_distance),
            ("boundary_distance", self.boundary_distance),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(name, format!("must be a positive length, got {v}")));
            }
        }
        for (name, v) in [
            ("max_shift", self.max_shift),
            ("max_turn", self.max_turn),
            ("translation_tolerance", self.translation_tolerance),
            ("rotation_tolerance", self.rotation_tolerance),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(invalid(name, format!("must be finite and >= 0, got {v}")));
            }
        }
        if self.rounds == 0 {
            return Err(invalid("rounds", "must be positive"));
        }
        if self.max_icp_points == 0 {
            return Err(invalid("max_icp_points", "must be positive"));
        }
        if self.coarse_icp_points.is_some_and(|c| c < MIN_POINTS) {
            return Err(invalid(
                "coarse_icp_points",
                format!("must be at least {MIN_POINTS}"),
            ));
        }
        Ok(())
    }
}

/// Polishes every pose of `starts` (model -> sensor; the sensor at the origin): when
/// `coarse`, first point-to-point ICP of the surface samples that face the sensor (at most
/// `coarse_icp_points` of them, an even share) within `coarse_distance`; then `rounds` of
/// joint ICP ([`joint_icp`]) of those samples, point to plane within `fine_distance`, and of
/// the seen view's edge points, point to line onto the boundary points within
/// `boundary_distance`, and, given an `image`, of the same edge points onto the image's
/// edges (see [`ImageTerm`]). The facing samples and the seen view are
/// chosen again each round. An ICP stops as soon as it moves a pose more than `max_shift` or
/// turns it more than `max_turn` from its start, and that step is not taken.
pub fn refine_poses(
    model: &PpfModel,
    samples: &SurfaceSamples,
    targets: &RefineTargets,
    starts: &[Pose],
    coarse: bool,
    params: &RefineParams,
    image: Option<&ImageTerm>,
) -> Result<Vec<Refined>> {
    params.check()?;
    if let Some(im) = image {
        im.check()?;
    }
    if model.params.kind != FeatureKind::Boundary {
        return Err(invalid("model", "must be a boundary (B2B-TL) model"));
    }
    starts
        .par_iter()
        .map(|t0| refine_one(model, samples, targets, t0, coarse, params, image))
        .collect()
}

/// Surface ICP from far off: point to point (it moves the part onto the surface it can
/// reach), at most this many iterations.
const COARSE_ITERATIONS: usize = 30;
/// Joint surface and boundary ICP per round, at most this many iterations.
const JOINT_ITERATIONS: usize = 10;

fn refine_one(
    model: &PpfModel,
    samples: &SurfaceSamples,
    targets: &RefineTargets,
    t0: &Pose,
    coarse: bool,
    p: &RefineParams,
    image: Option<&ImageTerm>,
) -> Result<Refined> {
    let close = |q: &Pose| {
        translation_distance(q, t0) <= p.max_shift && rotation_distance(q, t0) <= p.max_turn
    };
    let matching = |method, max_correspondence_distance, min_direction_cos: f32| IcpParams {
        method,
        max_iterations: COARSE_ITERATIONS,
        max_correspondence_distance,
        mad_factor: 3.0,
        min_direction_cos,
        translation_tolerance: p.translation_tolerance,
        rotation_tolerance: p.rotation_tolerance,
        patience: 0,
    };
    let coarse_icp = IcpParams {
        patience: p.coarse_patience,
        ..matching(
            IcpMethod::PointToPoint,
            p.coarse_distance,
            60f32.to_radians().cos(),
        )
    };
    let fine = matching(
        IcpMethod::PointToPlane,
        p.fine_distance,
        60f32.to_radians().cos(),
    );
    let edges = matching(
        IcpMethod::PointToPoint,
        p.boundary_distance,
        30f32.to_radians().cos(),
    );
    let stop = Convergence {
        max_iterations: JOINT_ITERATIONS,
        translation_tolerance: p.translation_tolerance,
        rotation_tolerance: p.rotation_tolerance,
    };
    let mut out = Refined {
        pose: *t0,
        fitness: 0.0,
        rmse: 0.0,
        iterations: 0,
    };
    for round in 0..p.rounds {
        // The samples on the side that faces the sensor (at the origin), an even share.
        let r = RigidF32::from_pose(&out.pose);
        let facing: Vec<usize> = (0..samples.points.len())
            .filter(|&i| dot(r.rotate(samples.normals[i]), r.apply(samples.points[i])) < 0.0)
            .collect();
        let stride = facing.len().div_ceil(p.max_icp_points).max(1);
        let chosen: Vec<usize> = facing.into_iter().step_by(stride).collect();
        let src: Vec<Vec3> = chosen.iter().map(|&i| samples.points[i]).collect();
        let src_n: Vec<Vec3> = chosen.iter().map(|&i| samples.normals[i]).collect();
        let surface = targets.surface.as_ref().filter(|_| src.len() >= MIN_POINTS);
        let mut start = out.pose;
        if let (Some(surface), true) = (surface, coarse && round == 0) {
            // Far off, a sparser share (every `step`-th of `src`) finds the surface; never
            // fewer than the least points an ICP takes.
            let step = p
                .coarse_icp_points
                .map_or(1, |c| src.len().div_ceil(c).max(1));
            let every_step = |v: &[Vec3]| v.iter().step_by(step).copied().collect::<Vec<Vec3>>();
            let sparse = (step > 1)
                .then(|| (every_step(&src), every_step(&src_n)))
                .filter(|(s, _)| s.len() >= MIN_POINTS);
            let (c_src, c_n) = sparse
                .as_ref()
                .map_or((&src[..], &src_n[..]), |(s, n)| (&s[..], &n[..]));
            let c = icp_within(
                c_src,
                c_n,
                FeatureKind::Surface,
                surface,
                &start,
                &coarse_icp,
                close,
            )?;
            if close(&c.pose) {
                start = c.pose;
            }
            out.iterations += c.iterations;
        }
        let sel = &model.views[model.seen_view(&start) as usize];
        let bsrc: Vec<Vec3> = sel.iter().map(|&i| model.points[i as usize]).collect();
        let bsrc_d: Vec<Vec3> = sel.iter().map(|&i| model.directions[i as usize]).collect();
        let boundary = targets
            .boundary
            .as_ref()
            .filter(|_| bsrc.len() >= MIN_POINTS);
        let mut terms = Vec::with_capacity(2);
        if let Some(target) = surface {
            terms.push(IcpTerm {
                src: &src,
                src_dirs: &src_n,
                kind: FeatureKind::Surface,
                target,
                params: &fine,
            });
        }
        if let Some(target) = boundary {
            terms.push(IcpTerm {
                src: &bsrc,
                src_dirs: &bsrc_d,
                kind: FeatureKind::Boundary,
                target,
                params: &edges,
            });
        }
        let joint = if terms.is_empty() {
            None
        } else {
            let pulls = |pose: &Pose, rows: &mut Vec<_>| {
                if let Some(im) = image {
                    im.rows(model.diameter, &bsrc, pose, rows);
                }
            };
            Some(joint_icp_with(&terms, &start, &stop, close, pulls)?)
        };
        match joint {
            Some(j) if close(&j.pose) => {
                out.pose = j.pose;
                out.iterations += j.iterations;
                if surface.is_some() {
                    (out.fitness, out.rmse) = j.fits[0];
                }
            }
            // The coarse step alone still counts.
            _ => out.pose = start,
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image_score::{Camera, EdgeImage};
    use crate::model::ModelParams;
    use nalgebra::{Isometry3, Vector3};

    /// A box's 12 edges as boundary points with tangents, and its 6 faces sampled with
    /// outward normals (model frame, centred on the origin).
    fn box_part() -> (Vec<Vec3>, Vec<Vec3>, Vec<Vec3>, Vec<Vec3>) {
        let h = [30.0f32, 20.0, 10.0];
        let (mut ep, mut ed, mut sp, mut sn) = (vec![], vec![], vec![], vec![]);
        for axis in 0..3 {
            let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
            for sa in [-1.0f32, 1.0] {
                for sb in [-1.0f32, 1.0] {
                    for k in 0..=40 {
                        let mut p = [0.0; 3];
                        p[axis] = -h[axis] + 2.0 * h[axis] * k as f32 / 40.0;
                        p[a] = sa * h[a];
                        p[b] = sb * h[b];
                        let mut d = [0.0; 3];
                        d[axis] = 1.0;
                        ep.push(p);
                        ed.push(d);
                    }
                }
            }
            for s in [-1.0f32, 1.0] {
                for i in 0..=30 {
                    for j in 0..=30 {
                        let mut p = [0.0; 3];
                        p[axis] = s * h[axis];
                        p[a] = -h[a] + 2.0 * h[a] * i as f32 / 30.0;
                        p[b] = -h[b] + 2.0 * h[b] * j as f32 / 30.0;
                        let mut n = [0.0; 3];
                        n[axis] = s;
                        sp.push(p);
                        sn.push(n);
                    }
                }
            }
        }
        (ep, ed, sp, sn)
    }

    fn moved(t: &Pose, pts: &[Vec3], dirs: &[Vec3]) -> (Vec<Vec3>, Vec<Vec3>) {
        let r = RigidF32::from_pose(t);
        (
            pts.iter().map(|&p| r.apply(p)).collect(),
            dirs.iter().map(|&d| r.rotate(d)).collect(),
        )
    }

    fn setup() -> (PpfModel, SurfaceSamples, RefineTargets, Pose, RefineParams) {
        let (ep, ed, sp, sn) = box_part();
        let params = ModelParams {
            kind: FeatureKind::Boundary,
            sampling_fraction: 0.03,
            ..Default::default()
        };
        let model = PpfModel::build(&ep, &ed, None, params, "mm").unwrap();
        let truth = Isometry3::new(Vector3::new(5.0, -8.0, 400.0), Vector3::new(0.3, -0.2, 0.5));
        // The scene shows the faces that look at the sensor, and every edge.
        let (tp, tn) = moved(&truth, &sp, &sn);
        let seen: Vec<usize> = (0..tp.len()).filter(|&i| dot(tp[i], tn[i]) < 0.0).collect();
        let (bp, bt) = moved(&truth, &ep, &ed);
        let targets = RefineTargets::new(
            seen.iter().map(|&i| tp[i]).collect(),
            &seen.iter().map(|&i| tn[i]).collect::<Vec<_>>(),
            bp,
            &bt,
        )
        .unwrap();
        let samples = SurfaceSamples::new(sp, &sn).unwrap();
        let params = RefineParams {
            rounds: 2,
            coarse_distance: 0.05 * model.diameter,
            fine_distance: 0.015 * model.diameter,
            boundary_distance: 0.03 * model.diameter,
            max_shift: 0.15 * model.diameter as f64,
            max_turn: 20f64.to_radians(),
            max_icp_points: 1000,
            coarse_icp_points: None,
            coarse_patience: 0,
            translation_tolerance: 1e-4 * model.diameter as f64,
            rotation_tolerance: 1e-4,
        };
        (model, samples, targets, truth, params)
    }

    #[test]
    fn a_nearby_pose_is_brought_onto_the_part() {
        let (model, samples, targets, truth, mut params) = setup();
        // The offset in the model frame: about the part's centre, not the sensor's origin.
        let off = truth
            * Isometry3::new(
                Vector3::new(1.5, -1.0, 1.0),
                Vector3::new(0.04, 0.03, -0.05),
            );
        let mut found = vec![];
        // The whole facing share, then a sparse one for the coarse ICP.
        for coarse_points in [None, Some(MIN_POINTS * 3)] {
            params.coarse_icp_points = coarse_points;
            let r = refine_poses(&model, &samples, &targets, &[off], true, &params, None).unwrap();
            assert!(
                translation_distance(&r[0].pose, &truth) < 0.3,
                "{}",
                translation_distance(&r[0].pose, &truth)
            );
            assert!(rotation_distance(&r[0].pose, &truth).to_degrees() < 0.5);
            assert!(r[0].fitness > 0.9, "{}", r[0].fitness);
            assert!(r[0].iterations > 0);
            found.push(r[0].pose);
        }
        assert_ne!(found[0], found[1], "the sparse share was not used");
    }

    #[test]
    fn a_step_beyond_the_allowed_turn_is_not_taken() {
        let (model, samples, targets, truth, mut params) = setup();
        params.max_shift = 0.0;
        params.max_turn = 0.0;
        let off = truth * Isometry3::new(Vector3::new(1.5, -1.0, 1.0), Vector3::zeros());
        let r = refine_poses(&model, &samples, &targets, &[off], true, &params, None).unwrap();
        assert_eq!(r[0].pose, off);
    }

    #[test]
    fn same_result_whatever_the_thread_count() {
        let (model, samples, targets, truth, params) = setup();
        let starts: Vec<Pose> = (0..6)
            .map(|k| {
                truth
                    * Isometry3::new(
                        Vector3::new(k as f64 * 0.5, 1.0, -1.0),
                        Vector3::new(0.02 * k as f64, -0.03, 0.01),
                    )
            })
            .collect();
        let run = |n| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .unwrap()
                .install(|| {
                    refine_poses(&model, &samples, &targets, &starts, true, &params, None).unwrap()
                })
        };
        let (a, b) = (run(1), run(3));
        for (x, y) in a.iter().zip(&b) {
            assert!(translation_distance(&x.pose, &truth) < 0.5);
            assert_eq!(x.pose, y.pose);
            assert_eq!(x.iterations, y.iterations);
        }
    }

    /// An edge map of `pts` (camera frame) projected by `camera` into `w` x `h` pixels, and its
    /// distance map (two-pass chamfer, 1 and sqrt 2: close enough for a test).
    fn edge_image(
        camera: &Camera,
        pts: &[Vector3<f64>],
        w: usize,
        h: usize,
    ) -> (Vec<bool>, Vec<f32>) {
        let mut edges = vec![false; w * h];
        for q in pts {
            let [u, v] = camera.project(&nalgebra::Point3::from(*q));
            let (u, v) = (u.round() as i64, v.round() as i64);
            if u >= 0 && v >= 0 && (u as usize) < w && (v as usize) < h {
                edges[v as usize * w + u as usize] = true;
            }
        }
        let mut d: Vec<f32> = edges.iter().map(|&e| if e { 0.0 } else { 1e9 }).collect();
        let s = std::f32::consts::SQRT_2;
        for pass in 0..2 {
            for k in 0..w * h {
                let i = if pass == 0 { k } else { w * h - 1 - k };
                let (x, y) = ((i % w) as i64, (i / w) as i64);
                let sgn = if pass == 0 { -1 } else { 1 };
                for (dx, dy, c) in [(sgn, 0, 1.0), (0, sgn, 1.0), (sgn, sgn, s), (-sgn, sgn, s)] {
                    let (nx, ny) = (x + dx, y + dy);
                    if nx >= 0 && ny >= 0 && (nx as usize) < w && (ny as usize) < h {
                        d[i] = d[i].min(d[ny as usize * w + nx as usize] + c);
                    }
                }
            }
        }
        (edges, d)
    }

    #[test]
    fn the_image_term_pins_what_a_biased_surface_turns_off() {
        let (model, samples, _, truth, params) = setup();
        let (ep, _, sp, sn) = box_part();
        // The sensor's surface lies turned 3 degrees about the part's centre (a blurred,
        // biased cloud); the image shows the part where it is. No boundary points.
        let biased = truth
            * Isometry3::new(
                Vector3::zeros(),
                Vector3::new(0.0, 3f64.to_radians(), 1f64.to_radians()),
            );
        let (tp, tn) = moved(&biased, &sp, &sn);
        let seen: Vec<usize> = (0..tp.len()).filter(|&i| dot(tp[i], tn[i]) < 0.0).collect();
        let targets = RefineTargets::new(
            seen.iter().map(|&i| tp[i]).collect(),
            &seen.iter().map(|&i| tn[i]).collect::<Vec<_>>(),
            vec![],
            &[],
        )
        .unwrap();
        let camera = Camera {
            fx: 500.0,
            fy: 500.0,
            cx: 160.0,
            cy: 120.0,
            dist: [0.0; 5],
        };
        // The camera a little off the sensor, as a real rig's.
        let cam_from_sensor =
            Isometry3::new(Vector3::new(-20.0, 5.0, 0.0), Vector3::new(0.0, 0.02, 0.0));
        let wire: Vec<Vector3<f64>> = ep
            .iter()
            .map(|&[x, y, z]| {
                (cam_from_sensor * truth)
                    .transform_point(&nalgebra::Point3::new(x as f64, y as f64, z as f64))
                    .coords
            })
            .collect();
        let (edges, distance) = edge_image(&camera, &wire, 320, 240);
        let term = ImageTerm {
            camera,
            cam_from_sensor,
            image: EdgeImage {
                width: 320,
                height: 240,
                edges: &edges,
                distance: &distance,
            },
            reach: 0.1,
            weight: 10.0,
        };
        let start = truth
            * Isometry3::new(
                Vector3::new(0.5, -0.5, 0.5),
                Vector3::new(0.01, 0.01, -0.01),
            );
        let refine = |image: Option<&ImageTerm>| {
            refine_poses(&model, &samples, &targets, &[start], false, &params, image)
        };
        let (without, with) = (refine(None).unwrap(), refine(Some(&term)).unwrap());
        let (off_without, off_with) = (
            rotation_distance(&without[0].pose, &truth).to_degrees(),
            rotation_distance(&with[0].pose, &truth).to_degrees(),
        );
        assert!(
            off_without > 2.0,
            "the biased surface alone should leave it off, {off_without:.2} deg"
        );
        assert!(
            off_with < 0.5 * off_without,
            "{off_with:.2} deg with the image, {off_without:.2} without"
        );
        // A bad term is refused, not used.
        let bad = ImageTerm {
            weight: f64::NAN,
            ..term
        };
        let err = refine(Some(&bad)).unwrap_err();
        assert!(err.to_string().contains("image_weight"), "{err}");
    }

    #[test]
    fn mismatched_or_bad_input_is_refused() {
        assert!(
            RefineTargets::new(vec![[0.0; 3]; 12], &[[0.0, 0.0, 1.0]; 11], vec![], &[]).is_err()
        );
        assert!(SurfaceSamples::new(vec![[f32::NAN, 0.0, 0.0]], &[[0.0, 0.0, 1.0]]).is_err());
        let (model, samples, targets, truth, mut params) = setup();
        params.fine_distance = 0.0;
        assert!(refine_poses(&model, &samples, &targets, &[truth], true, &params, None).is_err());
        params.fine_distance = 1.0;
        params.rotation_tolerance = f64::NAN;
        assert!(refine_poses(&model, &samples, &targets, &[truth], true, &params, None).is_err());
        params.rotation_tolerance = 1e-4;
        params.coarse_icp_points = Some(9);
        let err =
            refine_poses(&model, &samples, &targets, &[truth], true, &params, None).unwrap_err();
        assert!(err.to_string().contains("coarse_icp_points"), "{err}");
        assert!(
            RefineTargets::new(vec![[f32::NAN, 0.0, 0.0]], &[[0.0, 0.0, 1.0]], vec![], &[])
                .is_err()
        );
    }
}

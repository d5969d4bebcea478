//! End-to-end engine checks on a synthetic edge model: thread-count independence and
//! tangent-sign independence.

use nalgebra::{Isometry3, Vector3};
use ppf_core::geometry::{rotation_distance, transform_point, translation_distance};
use ppf_core::{detect, FeatureKind, MatchParams, ModelParams, PpfModel, Vec3};

/// Edges of an asymmetric open box frame with tangents along the edges.
fn frame_edges() -> (Vec<Vec3>, Vec<Vec3>) {
    let corners = [
        [0.0, 0.0, 0.0],
        [60.0, 0.0, 0.0],
        [60.0, 30.0, 0.0],
        [0.0, 30.0, 0.0],
        [0.0, 0.0, 15.0],
        [60.0, 0.0, 15.0],
    ];
    let edges = [(0, 1), (1, 2), (2, 3), (3, 0), (0, 4), (1, 5), (4, 5)];
    let mut p = Vec::new();
    let mut t = Vec::new();
    for (a, b) in edges {
        let (a, b): (Vec3, Vec3) = (corners[a], corners[b]);
        let d = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        let n = (len / 1.0) as usize;
        for k in 0..n {
            let s = (k as f32 + 0.5) / n as f32;
            p.push([a[0] + s * d[0], a[1] + s * d[1], a[2] + s * d[2]]);
            t.push([d[0] / len, d[1] / len, d[2] / len]);
        }
    }
    (p, t)
}

fn scene(truth: &Isometry3<f64>, flip_every: usize) -> (Vec<Vec3>, Vec<Vec3>) {
    let (p, t) = frame_edges();
    let rot = Isometry3::from_parts(Default::default(), truth.rotation);
    let sp = p.iter().map(|&x| transform_point(truth, x)).collect();
    let st = t
        .iter()
        .enumerate()
        .map(|(i, &x)| {
            let u = transform_point(&rot, x);
            if flip_every > 0 && i % flip_every == 0 {
                [-u[0], -u[1], -u[2]]
            } else {
                u
            }
        })
        .collect();
    (sp, st)
}

fn model() -> PpfModel {
    let (p, t) = frame_edges();
    let params = ModelParams {
        kind: FeatureKind::Boundary,
        ..Default::default()
    };
    PpfModel::build(&p, &t, None, params, "mm").unwrap()
}

#[test]
fn same_poses_with_one_and_two_threads() {
    let m = model();
    let truth = Isometry3::new(Vector3::new(5.0, -3.0, 400.0), Vector3::new(0.4, -1.1, 0.3));
    let (sp, st) = scene(&truth, 0);
    let run = |n: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap();
        pool.install(|| detect(&m, &sp, &st, &MatchParams::default()).unwrap())
    };
    let (a, b) = (run(1), run(2));
    assert_eq!(a.detections.len(), b.detections.len());
    for (x, y) in a.detections.iter().zip(&b.detections) {
        assert_eq!(x.pose, y.pose);
        assert_eq!(x.votes, y.votes);
    }
    let top = &a.detections[0];
    assert!(rotation_distance(&top.pose, &truth).to_degrees() < 1.0);
    assert!(translation_distance(&top.pose, &truth) < 0.5);
}

#[test]
fn flipped_tangents_give_identical_votes_and_pose() {
    let m = model();
    let truth = Isometry3::new(
        Vector3::new(-20.0, 10.0, 350.0),
        Vector3::new(-0.7, 0.2, 2.0),
    );
    let params = MatchParams {
        refine: false,
        ..Default::default()
    };
    let (sp, st) = scene(&truth, 0);
    let base = detect(&m, &sp, &st, &params).unwrap();
    for flip_every in [1, 2, 3] {
        let (sp2, st2) = scene(&truth, flip_every);
        let other = detect(&m, &sp2, &st2, &params).unwrap();
        assert_eq!(base.detections[0].votes, other.detections[0].votes);
        assert!(rotation_distance(&base.detections[0].pose, &other.detections[0].pose) < 1e-9);
        assert!(translation_distance(&base.detections[0].pose, &other.detections[0].pose) < 1e-6);
    }
    assert!(rotation_distance(&base.detections[0].pose, &truth).to_degrees() < 3.0);
}

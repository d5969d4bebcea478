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

#[test]
fn views_share_their_points_and_the_seen_view_follows_the_pose() {
    use ppf_core::model_file::{from_bytes, to_bytes};
    use ppf_core::ViewSpec;
    let (p, t) = frame_edges();
    let params = ModelParams {
        kind: FeatureKind::Boundary,
        sampling_fraction: 0.03,
        ..Default::default()
    };
    let one = PpfModel::build(&p, &t, None, params.clone(), "mm").unwrap();
    // Two views that both show every point: the same points and the same table as one view.
    let pp: Vec<Vec3> = p.iter().chain(&p).copied().collect();
    let tt: Vec<Vec3> = t.iter().chain(&t).copied().collect();
    let ids: Vec<u32> = (0..pp.len()).map(|i| (i >= p.len()) as u32).collect();
    let dirs = [[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]];
    let spec = ViewSpec {
        point_view: &ids,
        directions: &dirs,
    };
    let two = PpfModel::build(&pp, &tt, Some(spec), params, "mm").unwrap();
    assert_eq!(two.points, one.points);
    assert_eq!(two.table, one.table);
    assert_eq!(two.views.len(), 2);
    assert_eq!(two.views[0], two.views[1]);
    // The part 300 mm in front of the sensor (along +z) shows it its -z side.
    let ahead = Isometry3::translation(0.0, 0.0, 300.0);
    assert_eq!(two.seen_view(&ahead), 1);
    let turned = ahead * Isometry3::rotation(Vector3::x() * std::f64::consts::PI);
    assert_eq!(two.seen_view(&turned), 0);
    // The file keeps the views.
    let (back, _) = from_bytes(&to_bytes(&two, "test")).unwrap();
    assert_eq!(back.views, two.views);
    assert_eq!(back.view_directions, two.view_directions);
    assert_eq!(back.table, two.table);
}

#[test]
fn damaged_tables_and_views_are_refused() {
    use ppf_core::model::HashTable;
    use ppf_core::model_file::{from_bytes, to_bytes};
    // An alpha beyond [-pi, pi] would stall the voting's bin arithmetic.
    let bad = HashTable::from_parts(vec![7], vec![0, 1], vec![0], vec![1e30], vec![0], 1);
    assert!(bad.unwrap_err().contains("outside [-pi, pi]"));
    let m = model();
    let mut empty = m.clone();
    empty.views.push(Vec::new());
    empty.view_directions.push([1.0, 0.0, 0.0]);
    let err = from_bytes(&to_bytes(&empty, "test")).unwrap_err();
    assert!(err.contains("without points"), "{err}");
    let mut skewed = m.clone();
    skewed.views.push(skewed.views[0].clone());
    skewed.view_directions = vec![[0.0, 0.0, 1.0], [0.0, 0.0, 2.0]];
    let err = from_bytes(&to_bytes(&skewed, "test")).unwrap_err();
    assert!(err.contains("unit vector"), "{err}");
    assert!(from_bytes(&to_bytes(&m, "test")).is_ok());
}

#[test]
fn capped_keys_cast_fewer_votes_and_still_find_the_pose() {
    let m = model();
    let truth = Isometry3::new(Vector3::new(8.0, 4.0, 380.0), Vector3::new(0.9, 0.3, -0.6));
    let (sp, st) = scene(&truth, 0);
    let with_cap = |cap: usize| {
        let mut params = MatchParams {
            refine: false,
            ..Default::default()
        };
        params.voting.max_entries_per_key = cap;
        detect(&m, &sp, &st, &params).unwrap()
    };
    let (all, huge, capped) = (with_cap(0), with_cap(usize::MAX / 2), with_cap(4));
    // A cap no key reaches reads every entry.
    assert_eq!(all.detections[0].votes, huge.detections[0].votes);
    assert_eq!(all.detections[0].pose, huge.detections[0].pose);
    // Parallel edges share keys: a small cap reads fewer of their entries.
    assert!(capped.detections[0].votes < all.detections[0].votes);
    let top = &capped.detections[0];
    assert!(rotation_distance(&top.pose, &truth).to_degrees() < 3.0);
    assert!(translation_distance(&top.pose, &truth) < 2.0);
}

//! Verification of pose hypotheses (Li et al.): the share of the candidate view's model points
//! that land near a scene point with an agreeing direction.

use crate::features::FeatureKind;
use crate::geometry::{dot, Pose, RigidF32, Vec3};
use crate::model::PpfModel;
use crate::scene::SceneCloud;

/// How close a transformed model point must come to a scene point to count.
#[derive(Clone, Copy, Debug)]
pub struct VerifyRule {
    /// Distance delta (model units).
    pub distance: f32,
    /// Minimum |cos| (tangents) or cos (normals) between the directions; -1 = no check.
    pub min_direction_cos: f32,
}

/// Direction agreement of two unit directions of `kind`.
#[inline]
pub fn directions_agree(kind: FeatureKind, a: Vec3, b: Vec3, min_cos: f32) -> bool {
    let c = dot(a, b);
    match kind {
        FeatureKind::Surface => c >= min_cos,
        FeatureKind::Boundary => c.abs() >= min_cos,
    }
}

/// Score in [0, 1]: matched points / `points.len()`, where `points` indexes model points. A scene
/// point marked in `explained` does not count (multi-instance rescoring). When `matched_out` is
/// given, the matched scene indices are appended to it.
pub fn score(
    model: &PpfModel,
    points: &[usize],
    pose: &Pose,
    scene: &SceneCloud,
    rule: &VerifyRule,
    explained: Option<&[bool]>,
    mut matched_out: Option<&mut Vec<usize>>,
) -> f32 {
    if points.is_empty() {
        return 0.0;
    }
    let t = RigidF32::from_pose(pose);
    let mut hits = 0usize;
    for &i in points {
        let p = t.apply(model.points[i]);
        let Some((j, _)) = scene.tree.nearest_within(p, rule.distance) else {
            continue;
        };
        if explained.is_some_and(|e| e[j]) {
            continue;
        }
        if rule.min_direction_cos > -1.0
            && !directions_agree(
                model.params.kind,
                t.rotate(model.directions[i]),
                scene.directions[j],
                rule.min_direction_cos,
            )
        {
            continue;
        }
        hits += 1;
        if let Some(out) = matched_out.as_deref_mut() {
            out.push(j);
        }
    }
    hits as f32 / points.len() as f32
}

/// At most `max` indices spread evenly over `all` (deterministic).
pub fn even_subset(all: &[usize], max: usize) -> Vec<usize> {
    if all.len() <= max || max == 0 {
        return all.to_vec();
    }
    (0..max).map(|k| all[k * all.len() / max]).collect()
}

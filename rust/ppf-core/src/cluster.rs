//! Greedy pose clustering by translation distance and geodesic rotation angle.

use crate::geometry::{mean_rotation, rotation_distance, translation_distance, Pose};
use nalgebra::{Isometry3, Translation3, Vector3};

/// Thresholds for two poses to fall into one cluster.
#[derive(Clone, Copy, Debug)]
pub struct ClusterRule {
    /// Largest translation difference (model units).
    pub max_translation: f64,
    /// Largest geodesic rotation angle (radians).
    pub max_rotation: f64,
}

/// Clusters of item indices. `order` lists the items best first; each item joins the first
/// cluster whose leader (its best item) is within the rule, else it leads a new cluster.
pub fn greedy_clusters(poses: &[Pose], order: &[usize], rule: &ClusterRule) -> Vec<Vec<usize>> {
    let mut clusters: Vec<Vec<usize>> = Vec::new();
    for &i in order {
        let home = clusters.iter_mut().find(|c| {
            let lead = &poses[c[0]];
            translation_distance(lead, &poses[i]) <= rule.max_translation
                && rotation_distance(lead, &poses[i]) <= rule.max_rotation
        });
        match home {
            Some(c) => c.push(i),
            None => clusters.push(vec![i]),
        }
    }
    clusters
}

/// Weighted mean pose: mean translation, sign-aligned mean rotation (orthonormal by construction).
pub fn mean_pose(poses: &[Pose], weights: &[f64]) -> Option<Pose> {
    let total: f64 = weights.iter().sum();
    if poses.is_empty() || total <= 0.0 {
        return None;
    }
    let t = poses
        .iter()
        .zip(weights)
        .fold(Vector3::zeros(), |a, (p, &w)| a + p.translation.vector * w)
        / total;
    let qs: Vec<_> = poses.iter().map(|p| p.rotation).collect();
    let q = mean_rotation(&qs, weights)?;
    Some(Isometry3::from_parts(Translation3::from(t), q))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clusters_split_by_rotation_and_mean_stays_orthonormal() {
        let a = Isometry3::new(Vector3::new(0.0, 0.0, 0.0), Vector3::new(0.0, 0.0, 0.5));
        let b = Isometry3::new(Vector3::new(0.1, 0.0, 0.0), Vector3::new(0.0, 0.0, 0.52));
        let c = Isometry3::new(Vector3::new(0.0, 0.0, 0.0), Vector3::new(0.0, 0.0, -0.5));
        let poses = vec![a, b, c];
        let cl = greedy_clusters(
            &poses,
            &[0, 1, 2],
            &ClusterRule {
                max_translation: 1.0,
                max_rotation: 0.2,
            },
        );
        assert_eq!(cl, vec![vec![0, 1], vec![2]]);
        let m = mean_pose(&[a, b], &[1.0, 3.0]).unwrap();
        let r = m.rotation.to_rotation_matrix();
        let e = (r.matrix().transpose() * r.matrix() - nalgebra::Matrix3::identity())
            .abs()
            .max();
        assert!(e < 1e-12);
        assert!((m.rotation.angle() - 0.515).abs() < 1e-3);
        assert!((m.translation.vector.x - 0.075).abs() < 1e-12);
    }
}

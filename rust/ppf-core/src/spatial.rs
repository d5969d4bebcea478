//! Spatial queries over point sets: the one home of the kd-tree (kiddo).

use crate::error::{invalid, Result};
use crate::geometry::{is_finite, Vec3};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use std::num::NonZeroUsize;

/// An immutable kd-tree over finite points; items are indices into the input slice.
pub struct PointTree {
    tree: ImmutableKdTree<f32, 3>,
    len: usize,
}

impl PointTree {
    /// Builds the tree. Every point must be finite and the set non-empty.
    pub fn new(points: &[Vec3], argument: &'static str) -> Result<Self> {
        if points.is_empty() {
            return Err(invalid(argument, "needs at least one point, got none"));
        }
        if let Some(i) = points.iter().position(|p| !is_finite(*p)) {
            return Err(invalid(argument, format!("point {i} is not finite")));
        }
        Ok(PointTree {
            tree: ImmutableKdTree::new_from_slice(points),
            len: points.len(),
        })
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Index of and squared distance to the nearest point within `radius` of `q`, if any.
    /// Bounded: far cheaper than `nearest` when most queries have a near point or none.
    #[inline]
    pub fn nearest_within(&self, q: Vec3, radius: f32) -> Option<(usize, f32)> {
        self.tree
            .nearest_n_within::<SquaredEuclidean>(&q, radius * radius, NonZeroUsize::MIN, false)
            .first()
            .map(|n| (n.item as usize, n.distance))
    }

    /// Indices of all points within `radius` of `q`, in ascending index order (deterministic
    /// whatever the tree layout).
    pub fn within(&self, q: Vec3, radius: f32) -> Vec<usize> {
        let mut v: Vec<usize> = self
            .tree
            .within_unsorted::<SquaredEuclidean>(&q, radius * radius)
            .into_iter()
            .map(|n| n.item as usize)
            .collect();
        v.sort_unstable();
        v
    }

    /// Indices of the `k` nearest points, nearest first (ties broken by index).
    pub fn knn(&self, q: Vec3, k: usize) -> Vec<(usize, f32)> {
        let k = NonZeroUsize::new(k.min(self.len).max(1)).expect("k >= 1");
        let mut v: Vec<(usize, f32)> = self
            .tree
            .nearest_n::<SquaredEuclidean>(&q, k)
            .into_iter()
            .map(|n| (n.item as usize, n.distance))
            .collect();
        v.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn queries_match_brute_force() {
        let pts: Vec<Vec3> = (0..500)
            .map(|i| {
                let f = i as f32;
                [
                    (f * 0.37).sin() * 10.0,
                    (f * 0.11).cos() * 10.0,
                    (f * 0.07).sin() * 5.0,
                ]
            })
            .collect();
        let tree = PointTree::new(&pts, "points").unwrap();
        let q = [1.0, -2.0, 0.5];
        let mut brute: Vec<(usize, f32)> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| (i, crate::geometry::dist2(*p, q)))
            .collect();
        brute.sort_by(|a, b| a.1.total_cmp(&b.1));
        assert_eq!(
            tree.nearest_within(q, brute[0].1.sqrt() + 0.01)
                .map(|x| x.0),
            Some(brute[0].0)
        );
        assert_eq!(tree.nearest_within(q, brute[0].1.sqrt() * 0.99), None);
        let k = tree.knn(q, 7);
        assert_eq!(
            k.iter().map(|x| x.0).collect::<Vec<_>>(),
            brute[..7].iter().map(|x| x.0).collect::<Vec<_>>()
        );
        let w = tree.within(q, 4.0);
        let mut bw: Vec<usize> = brute.iter().filter(|x| x.1 <= 16.0).map(|x| x.0).collect();
        bw.sort();
        assert_eq!(w, bw);
    }

    #[test]
    fn empty_and_nan_are_refused() {
        assert!(PointTree::new(&[], "points").is_err());
        assert!(PointTree::new(&[[0.0, f32::NAN, 0.0]], "points").is_err());
    }
}

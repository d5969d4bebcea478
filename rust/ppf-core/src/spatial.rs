//! Spatial queries over point sets: the one home of the kd-tree (kiddo).

use crate::error::{invalid, Result};
use crate::geometry::{is_finite, Vec3};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use std::num::NonZeroUsize;
use std::sync::OnceLock;

/// Radii a tree keeps a [`NearGrid`] for (ICP and verification ask with two or three).
const NEAR_GRIDS: usize = 4;
/// A grid of more cells than this is not built: the tree answers alone.
const MAX_GRID_CELLS: usize = 1 << 26;

/// An immutable kd-tree over finite points; items are indices into the input slice.
pub struct PointTree {
    tree: ImmutableKdTree<f32, 3>,
    points: Vec<Vec3>,
    /// Per radius asked for, built on first use: (radius bits, its grid, None when too big).
    near: [OnceLock<(u32, Option<NearGrid>)>; NEAR_GRIDS],
}

/// Cells (side a little over `radius`) that hold a point or touch one that does, as bits.
/// A query whose cell is not marked has no point within `radius`: most of the ICP's and the
/// verification's queries are such misses (a wrong pose, an occluded sample), and the bit
/// answers them for a fraction of a tree search. Exact: a point within the radius lies in
/// the query's cell or a neighbour of it.
struct NearGrid {
    origin: [f64; 3],
    inv_cell: f64,
    dims: [usize; 3],
    bits: Vec<u64>,
}

impl NearGrid {
    fn new(points: &[Vec3], radius: f32) -> Option<Self> {
        if !(radius.is_finite() && radius > 0.0) {
            return None;
        }
        // A cell a little wider than the radius keeps rounding from splitting a pair
        // within it across two cells.
        let cell = radius as f64 * 1.001;
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in points {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a] as f64);
                hi[a] = hi[a].max(p[a] as f64);
            }
        }
        // Spare cells on each side hold the marks around the outermost points.
        let inv_cell = 1.0 / cell;
        let origin = [lo[0] - 1.5 * cell, lo[1] - 1.5 * cell, lo[2] - 1.5 * cell];
        let mut dims = [0usize; 3];
        for a in 0..3 {
            let n = (hi[a] - origin[a]) * inv_cell + 3.0;
            if !(n.is_finite() && n <= MAX_GRID_CELLS as f64) {
                return None;
            }
            dims[a] = n as usize;
        }
        let cells = dims[0].checked_mul(dims[1])?.checked_mul(dims[2])?;
        if cells > MAX_GRID_CELLS {
            return None;
        }
        let mut grid = NearGrid {
            origin,
            inv_cell,
            dims,
            bits: vec![0; cells.div_ceil(64)],
        };
        for p in points {
            let c = grid.cell_of(*p)?;
            let span = |a: usize| c[a].saturating_sub(1)..=(c[a] + 1).min(dims[a] - 1);
            for x in span(0) {
                for y in span(1) {
                    for z in span(2) {
                        let i = grid.index([x, y, z]);
                        grid.bits[i / 64] |= 1 << (i % 64);
                    }
                }
            }
        }
        Some(grid)
    }

    #[inline]
    fn cell_of(&self, q: Vec3) -> Option<[usize; 3]> {
        let mut c = [0usize; 3];
        for a in 0..3 {
            // Truncation is the floor here (f >= 0); `floor` is a libm call on baseline x86-64.
            let f = (q[a] as f64 - self.origin[a]) * self.inv_cell;
            if !(f >= 0.0 && f < self.dims[a] as f64) {
                return None;
            }
            c[a] = f as usize;
        }
        Some(c)
    }

    #[inline]
    fn index(&self, c: [usize; 3]) -> usize {
        (c[0] * self.dims[1] + c[1]) * self.dims[2] + c[2]
    }

    /// False only where no point lies within the radius of `q` (a finite query).
    #[inline]
    fn may_hold(&self, q: Vec3) -> bool {
        match self.cell_of(q) {
            Some(c) => {
                let i = self.index(c);
                self.bits[i / 64] >> (i % 64) & 1 == 1
            }
            // Outside the marked box: more than a cell from every point.
            None => false,
        }
    }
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
            points: points.to_vec(),
            near: Default::default(),
        })
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The grid for exactly `radius`, built on first use while a slot is free.
    #[inline]
    fn near_grid(&self, radius: f32) -> Option<&NearGrid> {
        let bits = radius.to_bits();
        for slot in &self.near {
            let (r, grid) = slot.get_or_init(|| (bits, NearGrid::new(&self.points, radius)));
            if *r == bits {
                return grid.as_ref();
            }
        }
        None
    }

    /// Index of and squared distance to the nearest point within `radius` of `q`, if any.
    /// Bounded: far cheaper than `nearest` when most queries have a near point or none.
    #[inline]
    pub fn nearest_within(&self, q: Vec3, radius: f32) -> Option<(usize, f32)> {
        if is_finite(q) && self.near_grid(radius).is_some_and(|g| !g.may_hold(q)) {
            return None;
        }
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
        let k = NonZeroUsize::new(k.min(self.points.len()).max(1)).expect("k >= 1");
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

    /// The grid answers a query only where the tree would find nothing: every answer is the
    /// brute-force one, for radii with a grid of their own and past the last free slot, for
    /// queries beside the points, far off and on cell borders.
    #[test]
    fn nearest_within_matches_brute_force_with_and_without_a_grid() {
        let mut s = 12345u64;
        let mut rnd = move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 24) as f32
        };
        // Points on two planes of a 40 x 30 x 10 box, as a scene's surfaces are.
        let pts: Vec<Vec3> = (0..3000)
            .map(|i| {
                [
                    40.0 * rnd(),
                    30.0 * rnd(),
                    if i % 2 == 0 { 0.0 } else { 10.0 * rnd() },
                ]
            })
            .collect();
        let tree = PointTree::new(&pts, "points").unwrap();
        let brute = |q: Vec3, r: f32| -> Option<usize> {
            let (i, d) = pts
                .iter()
                .enumerate()
                .map(|(i, p)| (i, crate::geometry::dist2(*p, q)))
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap();
            (d <= r * r).then_some(i)
        };
        let (mut hits, mut misses) = (0, 0);
        // Six radii: four take the slots (0.05 has too many cells for a grid), the last two are
        // answered by the tree alone.
        for &r in &[0.3f32, 1.0, 0.05, 2.5, 0.7, 4.0] {
            for k in 0..2000 {
                let q = match k % 4 {
                    // Near a point, within about the radius.
                    0 | 1 => {
                        let p = pts[k * 7 % pts.len()];
                        [
                            p[0] + r * (2.0 * rnd() - 1.0),
                            p[1] + r * (2.0 * rnd() - 1.0),
                            p[2] + r * (2.0 * rnd() - 1.0),
                        ]
                    }
                    // Anywhere around the box, far off included.
                    2 => [
                        80.0 * rnd() - 20.0,
                        60.0 * rnd() - 15.0,
                        30.0 * rnd() - 10.0,
                    ],
                    // Exactly one radius off a point along an axis.
                    _ => {
                        let p = pts[k * 13 % pts.len()];
                        [p[0] + r, p[1], p[2]]
                    }
                };
                let got = tree.nearest_within(q, r).map(|x| x.0);
                assert_eq!(got, brute(q, r), "r {r} q {q:?}");
                if got.is_some() {
                    hits += 1;
                } else {
                    misses += 1;
                }
            }
        }
        assert!(hits > 3000 && misses > 3000, "{hits} hits, {misses} misses");
        let built: Vec<(f32, bool)> = tree
            .near
            .iter()
            .map(|slot| {
                slot.get()
                    .map(|(r, g)| (f32::from_bits(*r), g.is_some()))
                    .unwrap()
            })
            .collect();
        assert_eq!(
            built,
            vec![(0.3, true), (1.0, true), (0.05, false), (2.5, true)]
        );
    }

    #[test]
    fn empty_and_nan_are_refused() {
        assert!(PointTree::new(&[], "points").is_err());
        assert!(PointTree::new(&[[0.0, f32::NAN, 0.0]], "points").is_err());
    }
}

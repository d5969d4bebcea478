//! Spatial queries over point sets: the one home of the kd-tree (kiddo) and of the cell grids
//! that answer the fixed-radius nearest-point queries.

use crate::error::{invalid, Result};
use crate::geometry::{dist2, is_finite, Vec3};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use std::num::NonZeroUsize;
use std::sync::OnceLock;

/// Radii a tree keeps a [`CellGrid`] for (ICP and verification ask with two or three).
const CELL_GRIDS: usize = 4;
/// A grid of more cells than this is not built: the kd-tree answers alone.
const MAX_GRID_CELLS: usize = 1 << 24;

/// An immutable kd-tree over finite points; items are indices into the input slice.
pub struct PointTree {
    tree: ImmutableKdTree<f32, 3>,
    points: Vec<Vec3>,
    /// Per radius asked for, built on first use: (radius bits, its grid, None when too big).
    grids: [OnceLock<(u32, Option<CellGrid>)>; CELL_GRIDS],
}

/// A query's column of cells and the eight around it, as (x, y) offsets: its own first, then
/// those beside it, then the diagonal ones (the nearer ones find a close point early and let
/// the farther ones be skipped).
const COLUMNS: [(isize, isize); 9] = [
    (0, 0),
    (-1, 0),
    (1, 0),
    (0, -1),
    (0, 1),
    (-1, -1),
    (-1, 1),
    (1, -1),
    (1, 1),
];

/// The points binned in cells a little wider than one query radius: the nearest point within
/// that radius lies in the query's cell or one of its 26 neighbours, so a query reads at most
/// 27 cells, and one whose cell no point is near (a bit says) none. Most of the ICP's and the
/// verification's queries have no point within the radius (a wrong pose, an occluded sample),
/// and the grid answers every query in a fraction of a kd-tree search. Occupied cells are
/// found by rank in a bit set, so the memory goes with the points, not the cells.
struct CellGrid {
    origin: [f64; 3],
    inv_cell: f64,
    dims: [usize; 3],
    /// Cells that hold a point or touch one that does.
    near: Vec<u64>,
    /// Cells that hold a point, and per 64 of them how many before.
    occupied: Vec<u64>,
    rank: Vec<u32>,
    /// Per occupied cell, in cell order, its first member (one more entry: the end).
    starts: Vec<u32>,
    /// The points by cell, then by index, with their indices.
    members: Vec<(Vec3, u32)>,
}

impl CellGrid {
    fn new(points: &[Vec3], radius: f32) -> Option<Self> {
        if !(radius.is_finite() && radius > 0.0) {
            return None;
        }
        // A cell a little wider than the radius keeps rounding from splitting a pair
        // within it across two cells that are not neighbours.
        let cell = radius as f64 * 1.001;
        let inv_cell = 1.0 / cell;
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in points {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a] as f64);
                hi[a] = hi[a].max(p[a] as f64);
            }
        }
        // Spare cells on each side hold the marks around the outermost points.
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
        let words = cells.div_ceil(64);
        let mut grid = CellGrid {
            origin,
            inv_cell,
            dims,
            near: vec![0; words],
            occupied: vec![0; words],
            rank: Vec::with_capacity(words),
            starts: Vec::new(),
            members: Vec::with_capacity(points.len()),
        };
        let mut keyed: Vec<(usize, u32)> = Vec::with_capacity(points.len());
        for (i, p) in points.iter().enumerate() {
            let c = grid.cell_of(*p)?;
            let span = |a: usize| c[a].saturating_sub(1)..=(c[a] + 1).min(dims[a] - 1);
            for x in span(0) {
                for y in span(1) {
                    for z in span(2) {
                        let i = grid.index([x, y, z]);
                        set(&mut grid.near, i);
                    }
                }
            }
            let at = grid.index(c);
            set(&mut grid.occupied, at);
            keyed.push((at, i as u32));
        }
        keyed.sort_unstable();
        let mut before = 0u32;
        for w in &grid.occupied {
            grid.rank.push(before);
            before += w.count_ones();
        }
        grid.starts.reserve(before as usize + 1);
        let mut last = usize::MAX;
        for (k, &(at, i)) in keyed.iter().enumerate() {
            if at != last {
                grid.starts.push(k as u32);
                last = at;
            }
            grid.members.push((points[i as usize], i));
        }
        grid.starts.push(keyed.len() as u32);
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

    /// The occupied bits of the `n` (at most 3) cells from cell `i` on, lowest first.
    #[inline]
    fn occupied_from(&self, i: usize, n: usize) -> u64 {
        let (w, b) = (i / 64, i % 64);
        let mut v = self.occupied[w] >> b;
        if b + n > 64 {
            v |= self.occupied[w + 1] << (64 - b);
        }
        v & ((1u64 << n) - 1)
    }

    /// Occupied cells before cell `i`.
    #[inline]
    fn rank_of(&self, i: usize) -> usize {
        let (w, b) = (i / 64, i % 64);
        self.rank[w] as usize + (self.occupied[w] & ((1u64 << b) - 1)).count_ones() as usize
    }

    /// As [`PointTree::nearest_within`] for the grid's radius, `r2` its square; of points at
    /// one distance, the lowest index.
    #[inline]
    fn nearest_within(&self, q: Vec3, r2: f32) -> Option<(usize, f32)> {
        // Outside the marked box, or in an unmarked cell: more than a cell from every point.
        let c = self.cell_of(q)?;
        let at = self.index(c);
        if self.near[at / 64] >> (at % 64) & 1 == 0 {
            return None;
        }
        // Per axis, a lower bound on the squared distance from `q` to any point of the
        // neighbouring cell below and above: a neighbour whose bound exceeds the best distance
        // found so far holds no nearer point (nor one as near: ties go by index), and is not
        // read. Most queries find their point in their own cell, well inside the radius.
        // The gaps are shrunk by 1e-4 cell against rounding (the cell of a point is found in
        // f64, its distance in f32), so a cell is skipped only when none of its points can
        // come out at or below the best distance.
        let cell = 1.0 / self.inv_cell;
        let mut below = [0f64; 3];
        let mut above = [0f64; 3];
        for a in 0..3 {
            let f = (q[a] as f64 - self.origin[a]) * self.inv_cell - c[a] as f64;
            let lo = (f - 1e-4).max(0.0) * cell;
            let hi = (1.0 - f - 1e-4).max(0.0) * cell;
            (below[a], above[a]) = (lo * lo, hi * hi);
        }
        // The bound for an offset of -1, 0 or +1 cells along axis `a`.
        let gap = |a: usize, o: isize| match o {
            -1 => below[a],
            1 => above[a],
            _ => 0.0,
        };
        let mut best: Option<(u32, f32)> = None;
        // Whether no point within `bound` can beat the best so far (or, while none is found,
        // lie within the radius), with a relative margin for the f32 distances' rounding. A
        // bound under 1e-30 is never trusted: squares that small lose f32's precision (two
        // points 1e-23 apart both come out at 0, and the lower index must still win).
        let beaten = |bound: f64, best: Option<(u32, f32)>| {
            bound >= 1e-30 && bound * (1.0 - 1e-5) > best.map_or(r2, |b| b.1) as f64
        };
        for (dx, dy) in COLUMNS {
            // Off the grid: below 0 wraps to far above.
            let (x, y) = (c[0].wrapping_add_signed(dx), c[1].wrapping_add_signed(dy));
            if x >= self.dims[0] || y >= self.dims[1] {
                continue;
            }
            let column = gap(0, dx) + gap(1, dy);
            if beaten(column, best) {
                continue;
            }
            // A column's (up to) three cells are consecutive, and so are their members: the
            // cells read are one run, its ends dropped when beaten.
            let mut z0 = c[2].saturating_sub(1);
            if z0 < c[2] && beaten(column + below[2], best) {
                z0 = c[2];
            }
            let mut z1 = (c[2] + 1).min(self.dims[2] - 1);
            if z1 > c[2] && beaten(column + above[2], best) {
                z1 = c[2];
            }
            let lo = self.index([x, y, z0]);
            let held = self.occupied_from(lo, z1 - z0 + 1);
            if held == 0 {
                continue;
            }
            let first = self.rank_of(lo);
            let end = first + held.count_ones() as usize;
            let (s, e) = (self.starts[first] as usize, self.starts[end] as usize);
            for &(p, i) in &self.members[s..e] {
                let d = dist2(q, p);
                if d <= r2 && best.is_none_or(|(bi, bd)| d < bd || (d == bd && i < bi)) {
                    best = Some((i, d));
                }
            }
        }
        best.map(|(i, d)| (i as usize, d))
    }
}

#[inline]
fn set(bits: &mut [u64], i: usize) {
    bits[i / 64] |= 1 << (i % 64);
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
            grids: Default::default(),
        })
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The grid for exactly `radius`, built on first use while a slot is free. (Past four
    /// radii the kd-tree answers; which radii hold the slots may then follow the threads'
    /// order, which only a tie between two points at one distance could show.)
    #[inline]
    fn grid(&self, radius: f32) -> Option<&CellGrid> {
        let bits = radius.to_bits();
        for slot in &self.grids {
            let (r, grid) = slot.get_or_init(|| (bits, CellGrid::new(&self.points, radius)));
            if *r == bits {
                return grid.as_ref();
            }
        }
        None
    }

    /// Index of and squared distance to the nearest point within `radius` of `q`, if any
    /// (of points at one distance, the lowest index where a grid answers). Answered by the
    /// radius's [`CellGrid`] where it has one, by the kd-tree otherwise.
    #[inline]
    pub fn nearest_within(&self, q: Vec3, radius: f32) -> Option<(usize, f32)> {
        if is_finite(q) {
            if let Some(g) = self.grid(radius) {
                return g.nearest_within(q, radius * radius);
            }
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

    /// Two points 1e-23 from a query, in neighbouring cells, whose squared distances both
    /// round to 0 in f32: the lower index wins, as comparing every point does (a bound of
    /// 8e-47 once skipped its cell against a best of 0).
    #[test]
    fn a_tie_in_distances_too_small_for_f32_goes_to_the_lower_index() {
        let r = 1e-20f32;
        let b = 0.5 * r as f64 * 1.001;
        let pts: Vec<Vec3> = vec![
            [(b - 5e-24) as f32, 0.0, 0.0],
            [(b + 2e-23) as f32, 0.0, 0.0],
            [0.0, 0.0, 0.0],
        ];
        let q: Vec3 = [(b + 1e-23) as f32, 0.0, 0.0];
        assert_eq!((dist2(pts[0], q), dist2(pts[1], q)), (0.0, 0.0));
        let tree = PointTree::new(&pts, "p").unwrap();
        assert_eq!(tree.nearest_within(q, r).map(|x| x.0), Some(0));
    }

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
            .grids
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
        // Of two points at one place, a grid answers with the lower index.
        let mut twins = pts.clone();
        twins[2999] = twins[17];
        let tree = PointTree::new(&twins, "points").unwrap();
        assert_eq!(tree.nearest_within(twins[17], 0.3).map(|x| x.0), Some(17));
    }

    #[test]
    fn empty_and_nan_are_refused() {
        assert!(PointTree::new(&[], "points").is_err());
        assert!(PointTree::new(&[[0.0, f32::NAN, 0.0]], "points").is_err());
    }
}

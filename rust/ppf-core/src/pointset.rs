//! Point-set preparation: voxel downsampling, surface normals (organized grids and kNN) and
//! tangent lines of boundary points.

use crate::error::{invalid, Result};
use crate::geometry::{cross, dist2, dot, is_finite, normalize, sub, Vec3};
use crate::spatial::PointTree;
use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rayon::prelude::*;

/// Indices of one representative point per voxel of edge `voxel_size`: the input point nearest
/// to its voxel's centroid (a real point, so its normal or tangent stays valid). Output order is
/// the voxels' lexicographic order, which makes it independent of thread count.
pub fn voxel_downsample(points: &[Vec3], voxel_size: f32) -> Result<Vec<usize>> {
    Ok(voxel_groups(points, voxel_size)?.0)
}

/// [`voxel_downsample`]'s representatives, and for every input point the position of its
/// voxel's representative in that list (`u32::MAX` for a non-finite point).
pub fn voxel_groups(points: &[Vec3], voxel_size: f32) -> Result<(Vec<usize>, Vec<u32>)> {
    if !(voxel_size.is_finite() && voxel_size > 0.0) {
        return Err(invalid(
            "voxel_size",
            format!("must be a positive length, got {voxel_size}"),
        ));
    }
    let mut keyed: Vec<([i64; 3], usize)> = points
        .iter()
        .enumerate()
        .filter(|(_, p)| is_finite(**p))
        .map(|(i, p)| {
            let k = [
                (p[0] / voxel_size).floor() as i64,
                (p[1] / voxel_size).floor() as i64,
                (p[2] / voxel_size).floor() as i64,
            ];
            (k, i)
        })
        .collect();
    keyed.par_sort_unstable();
    let mut out = Vec::new();
    let mut group_of = vec![u32::MAX; points.len()];
    let mut start = 0;
    while start < keyed.len() {
        let mut end = start + 1;
        while end < keyed.len() && keyed[end].0 == keyed[start].0 {
            end += 1;
        }
        let group = &keyed[start..end];
        let mut c = [0f64; 3];
        for &(_, i) in group {
            for a in 0..3 {
                c[a] += points[i][a] as f64;
            }
            group_of[i] = out.len() as u32;
        }
        let n = group.len() as f64;
        let c = [(c[0] / n) as f32, (c[1] / n) as f32, (c[2] / n) as f32];
        let best = group
            .iter()
            .map(|&(_, i)| (dist2(points[i], c), i))
            .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
            .map(|x| x.1)
            .expect("non-empty group");
        out.push(best);
        start = end;
    }
    Ok((out, group_of))
}

/// Covariance eigen-decomposition of a set of points (f64 accumulation); eigenvalues ascending.
fn principal_axes(
    points: impl Iterator<Item = Vec3> + Clone,
) -> Option<(Vector3<f64>, Matrix3<f64>)> {
    let mut n = 0usize;
    let mut mean = Vector3::zeros();
    for p in points.clone() {
        mean += Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        n += 1;
    }
    if n < 2 {
        return None;
    }
    mean /= n as f64;
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) - mean;
        cov += d * d.transpose();
    }
    let eig = SymmetricEigen::new(cov / n as f64);
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let vals = Vector3::new(
        eig.eigenvalues[idx[0]],
        eig.eigenvalues[idx[1]],
        eig.eigenvalues[idx[2]],
    );
    let vecs = Matrix3::from_columns(&[
        eig.eigenvectors.column(idx[0]).into_owned(),
        eig.eigenvectors.column(idx[1]).into_owned(),
        eig.eigenvectors.column(idx[2]).into_owned(),
    ]);
    Some((vals, vecs))
}

fn to_vec3(v: &Vector3<f64>) -> Vec3 {
    [v.x as f32, v.y as f32, v.z as f32]
}

/// Normal from a neighbourhood by PCA, flipped to face `viewpoint`.
fn pca_normal(neigh: &[Vec3], centre: Vec3, viewpoint: Vec3) -> Option<Vec3> {
    if neigh.len() < 3 {
        return None;
    }
    let (vals, vecs) = principal_axes(neigh.iter().copied())?;
    // A line-like neighbourhood has no defined normal.
    if vals[1] <= 1e-12 * vals[2].max(1e-30) {
        return None;
    }
    let n = normalize(to_vec3(&vecs.column(0).into_owned()))?;
    let to_view = sub(viewpoint, centre);
    Some(if dot(n, to_view) < 0.0 {
        [-n[0], -n[1], -n[2]]
    } else {
        n
    })
}

/// Edge cells of an organized grid (`rows` x `cols`, row-major) of `points` with `normals`
/// and `depth` (distance from the viewer; NaN where nothing was seen), between 8-connected
/// neighbours:
/// - a depth step above `jump` that also leaves the surface by half of it (along a face seen
///   at a grazing angle neighbouring cells differ much in depth, but stay on the face),
///   marked on the nearer cell;
/// - a crease, normals whose cosine is below `crease_cos`, marked on the first cell of the
///   pair in scan order (the cell to the left or above; above-right for a diagonal);
/// - with `silhouettes`, a seen cell beside one with no data.
///
/// Differences and dot products in f32, compared in f64, as numpy does for f32 arrays and
/// f64 thresholds (the MEAM model's renders were marked that way first). Each cell asks its
/// own 8 neighbours, so rows run in parallel and the mask never depends on the thread count.
#[allow(clippy::too_many_arguments)]
pub fn organized_edges(
    points: &[Vec3],
    normals: &[Vec3],
    depth: &[f32],
    rows: usize,
    cols: usize,
    jump: f64,
    crease_cos: f64,
    silhouettes: bool,
) -> Result<Vec<bool>> {
    let cells = rows.checked_mul(cols);
    if cells != Some(depth.len()) || points.len() != depth.len() || normals.len() != depth.len() {
        return Err(invalid(
            "points",
            format!(
                "expected {rows} x {cols} points, normals and depths, got {}, {} and {}",
                points.len(),
                normals.len(),
                depth.len()
            ),
        ));
    }
    if !(jump.is_finite() && jump > 0.0) {
        return Err(invalid(
            "jump",
            format!("must be a positive length, got {jump}"),
        ));
    }
    // Whether `a` (seen) is marked by its pair with `b`; `a_first`: `a` comes first in
    // scan order.
    let marked_by = |a: usize, b: usize, a_first: bool| -> bool {
        if !depth[b].is_finite() {
            return silhouettes;
        }
        let gap = sub(points[a], points[b]);
        let (x, y) = (dot(normals[a], gap).abs(), dot(normals[b], gap).abs());
        // NaN when either is (as numpy's maximum): no step where a normal is missing.
        let off = if x.is_nan() || y.is_nan() {
            f32::NAN
        } else {
            x.max(y)
        };
        let step = ((depth[a] - depth[b]).abs() as f64) > jump && (off as f64) > jump / 2.0;
        (step && depth[a] < depth[b])
            || (a_first && (dot(normals[a], normals[b]) as f64) < crease_cos)
    };
    let mut out = vec![false; depth.len()];
    out.par_chunks_mut(cols.max(1))
        .enumerate()
        .for_each(|(r, row)| {
            for (c, cell) in row.iter_mut().enumerate() {
                let a = r * cols + c;
                if !depth[a].is_finite() {
                    continue;
                }
                *cell = NEIGHBOURS.iter().any(|&(dr, dc)| {
                    let (rr, cc) = (r as isize + dr, c as isize + dc);
                    // The pairs are the (0, 1), (1, 0), (1, 1) and (1, -1) steps: `a` is
                    // first when its neighbour lies one of them after it.
                    let a_first = dr == 1 || (dr == 0 && dc == 1);
                    rr >= 0
                        && rr < rows as isize
                        && cc >= 0
                        && cc < cols as isize
                        && marked_by(a, rr as usize * cols + cc as usize, a_first)
                });
            }
        });
    Ok(out)
}

/// The 8 neighbours of a grid cell, (row, column) steps.
const NEIGHBOURS: [(isize, isize); 8] = [
    (-1, -1),
    (-1, 0),
    (-1, 1),
    (0, -1),
    (0, 1),
    (1, -1),
    (1, 0),
    (1, 1),
];

/// Normals of an organized cloud (`rows` x `cols`, row-major, NaN = no data) by PCA over the
/// `(2 * window + 1)^2` grid neighbourhood, using only neighbours within `max_distance` of the
/// centre so that depth jumps do not bend the normal. Normals face `viewpoint` (the sensor
/// origin for sensor-frame clouds). Cells without a normal are NaN.
pub fn normals_organized(
    grid: &[Vec3],
    rows: usize,
    cols: usize,
    window: usize,
    max_distance: f32,
    viewpoint: Vec3,
) -> Result<Vec<Vec3>> {
    if rows.checked_mul(cols) != Some(grid.len()) {
        return Err(invalid(
            "cloud",
            format!("expected {rows} x {cols} points, got {}", grid.len()),
        ));
    }
    if window == 0 {
        return Err(invalid("window", "must be at least 1"));
    }
    if !(max_distance.is_finite() && max_distance > 0.0) {
        return Err(invalid(
            "max_distance",
            format!("must be a positive length, got {max_distance}"),
        ));
    }
    let md2 = max_distance * max_distance;
    let w = window as isize;
    let out: Vec<Vec3> = (0..grid.len())
        .into_par_iter()
        .map_init(Vec::new, |neigh, idx| {
            let c = grid[idx];
            if !is_finite(c) {
                return [f32::NAN; 3];
            }
            let (r, k) = ((idx / cols) as isize, (idx % cols) as isize);
            neigh.clear();
            for dr in -w..=w {
                let rr = r + dr;
                if rr < 0 || rr >= rows as isize {
                    continue;
                }
                for dc in -w..=w {
                    let cc = k + dc;
                    if cc < 0 || cc >= cols as isize {
                        continue;
                    }
                    let p = grid[rr as usize * cols + cc as usize];
                    if is_finite(p) && dist2(p, c) <= md2 {
                        neigh.push(p);
                    }
                }
            }
            pca_normal(neigh, c, viewpoint).unwrap_or([f32::NAN; 3])
        })
        .collect();
    Ok(out)
}

/// Normals of unorganized points by PCA over the `k` nearest neighbours. With a `viewpoint`
/// they face it; without one they face away from the centroid (right for closed objects).
pub fn normals_knn(points: &[Vec3], k: usize, viewpoint: Option<Vec3>) -> Result<Vec<Vec3>> {
    if k < 3 {
        return Err(invalid(
            "k",
            format!("needs at least 3 neighbours, got {k}"),
        ));
    }
    let tree = PointTree::new(points, "points")?;
    let n = points.len() as f64;
    let centroid = points.iter().fold([0f64; 3], |a, p| {
        [a[0] + p[0] as f64, a[1] + p[1] as f64, a[2] + p[2] as f64]
    });
    let centroid = [
        (centroid[0] / n) as f32,
        (centroid[1] / n) as f32,
        (centroid[2] / n) as f32,
    ];
    Ok(points
        .par_iter()
        .map(|&p| {
            let neigh: Vec<Vec3> = tree.knn(p, k).into_iter().map(|(i, _)| points[i]).collect();
            match viewpoint {
                Some(v) => pca_normal(&neigh, p, v),
                None => pca_normal(&neigh, p, centroid).map(|n| [-n[0], -n[1], -n[2]]),
            }
            .unwrap_or([f32::NAN; 3])
        })
        .collect())
}

/// Parameters of [`tangents`].
#[derive(Clone, Debug)]
pub struct TangentParams {
    /// Neighbours (including the point itself) a line is fitted to.
    pub k: usize,
    /// A neighbour supports a line when it lies within this distance of it (length unit).
    pub inlier_distance: f32,
    /// Fraction of the `k` neighbours that must support the line, else the point is dropped.
    pub min_inlier_fraction: f32,
}

/// Tangent lines of boundary points: for each point a line is fitted robustly to its `k`
/// nearest neighbours (every neighbour pair proposes a line through the point's neighbourhood,
/// the one with most inliers wins, then PCA over its inliers); points whose neighbourhood is not
/// line-like are dropped. Returns the kept indices and their unit tangents, with the sign chosen
/// so the largest component is positive (a tangent line has no sign; consumers must not depend on it).
pub fn tangents(points: &[Vec3], params: &TangentParams) -> Result<(Vec<usize>, Vec<Vec3>)> {
    if params.k < 3 {
        return Err(invalid(
            "k",
            format!("needs at least 3 neighbours, got {}", params.k),
        ));
    }
    if !(params.inlier_distance.is_finite() && params.inlier_distance > 0.0) {
        return Err(invalid("inlier_distance", "must be a positive length"));
    }
    if !(0.0..=1.0).contains(&params.min_inlier_fraction) {
        return Err(invalid("min_inlier_fraction", "must be in [0, 1]"));
    }
    let tree = PointTree::new(points, "points")?;
    let tol2 = params.inlier_distance * params.inlier_distance;
    let needed = ((params.min_inlier_fraction * params.k as f32).ceil() as usize).max(3);
    let res: Vec<Option<Vec3>> = points
        .par_iter()
        .map(|&p| {
            let neigh: Vec<Vec3> = tree
                .knn(p, params.k)
                .into_iter()
                .map(|(i, _)| points[i])
                .collect();
            if neigh.len() < needed {
                return None;
            }
            let line_dist2 = |a: Vec3, dir: Vec3, q: Vec3| {
                let d = sub(q, a);
                let c = cross(d, dir);
                dot(c, c)
            };
            let mut best: Option<(usize, Vec3, Vec3)> = None;
            for i in 0..neigh.len() {
                for j in (i + 1)..neigh.len() {
                    let Some(dir) = normalize(sub(neigh[j], neigh[i])) else {
                        continue;
                    };
                    // The line must pass by the point itself.
                    if line_dist2(neigh[i], dir, p) > tol2 {
                        continue;
                    }
                    let count = neigh
                        .iter()
                        .filter(|&&q| line_dist2(neigh[i], dir, q) <= tol2)
                        .count();
                    if best.as_ref().is_none_or(|b| count > b.0) {
                        best = Some((count, neigh[i], dir));
                    }
                }
            }
            let (count, a, dir) = best?;
            if count < needed {
                return None;
            }
            let inliers: Vec<Vec3> = neigh
                .iter()
                .copied()
                .filter(|&q| line_dist2(a, dir, q) <= tol2)
                .collect();
            let (_, vecs) = principal_axes(inliers.iter().copied())?;
            let t = normalize(to_vec3(&vecs.column(2).into_owned()))?;
            let big = (0..3)
                .max_by(|&x, &y| t[x].abs().total_cmp(&t[y].abs()))
                .unwrap_or(0);
            Some(if t[big] < 0.0 {
                [-t[0], -t[1], -t[2]]
            } else {
                t
            })
        })
        .collect();
    let mut idx = Vec::new();
    let mut dirs = Vec::new();
    for (i, t) in res.into_iter().enumerate() {
        if let Some(t) = t {
            idx.push(i);
            dirs.push(t);
        }
    }
    Ok((idx, dirs))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn voxel_downsample_keeps_one_point_per_voxel() {
        let pts: Vec<Vec3> = (0..1000)
            .map(|i| {
                [
                    (i % 10) as f32 * 0.1,
                    (i / 10 % 10) as f32 * 0.1,
                    (i / 100) as f32 * 0.1,
                ]
            })
            .collect();
        let idx = voxel_downsample(&pts, 0.5).unwrap();
        assert_eq!(idx.len(), 8);
        assert!(voxel_downsample(&pts, 0.0).is_err());
    }

    /// A floor at depth 100 with a box 10 nearer on its middle columns, a roof ridge on the
    /// last rows and a hole: the box's rim is marked on the box, not on the floor; the ridge
    /// is a crease; the hole's border only with silhouettes; a steep face is no step.
    #[test]
    fn organized_edges_mark_steps_on_the_nearer_side_creases_and_silhouettes() {
        let (rows, cols) = (12usize, 12usize);
        let mut pts = vec![[0f32; 3]; rows * cols];
        let mut nrm = vec![[0f32, 0.0, -1.0]; rows * cols];
        let mut depth = vec![0f32; rows * cols];
        for r in 0..rows {
            for c in 0..cols {
                let i = r * cols + c;
                let z = if (4..8).contains(&c) && r < 6 {
                    90.0
                } else {
                    100.0
                };
                pts[i] = [c as f32, r as f32, z];
                depth[i] = z;
                if r >= 9 {
                    // A roof: its two sides' normals 90 degrees apart, meeting between columns 5 and 6.
                    let s = std::f32::consts::FRAC_1_SQRT_2;
                    nrm[i] = if c < 6 { [-s, 0.0, -s] } else { [s, 0.0, -s] };
                }
            }
        }
        depth[7 * cols + 10] = f32::NAN;
        let at = |m: &[bool], r: usize, c: usize| m[r * cols + c];
        let m = organized_edges(&pts, &nrm, &depth, rows, cols, 5.0, 0.5, false).unwrap();
        // The box's sides: columns 4 and 7 of rows 0-5 (the nearer side), and row 5 below it.
        assert!(at(&m, 2, 4) && at(&m, 2, 7) && at(&m, 5, 5));
        assert!(
            !at(&m, 2, 3) && !at(&m, 2, 8) && !at(&m, 6, 5),
            "the floor beside the box is not an edge"
        );
        assert!(!at(&m, 2, 5) && !at(&m, 1, 1), "inside a face is no edge");
        // The ridge: the first cell of each pair across it (the left one; the right one where
        // its diagonal pair runs down to the left), not the faces beside it.
        assert!(at(&m, 10, 5) && at(&m, 10, 6) && !at(&m, 11, 6));
        assert!(!at(&m, 10, 3) && !at(&m, 10, 8));
        assert!(!at(&m, 7, 9) && !at(&m, 7, 10), "no silhouettes asked for");
        let with = organized_edges(&pts, &nrm, &depth, rows, cols, 5.0, 0.5, true).unwrap();
        assert!(at(&with, 7, 9) && at(&with, 6, 10) && !at(&with, 7, 10));
        // A face seen at a grazing angle: depth steps of 10 per column along its own plane.
        let steep: Vec<Vec3> = (0..rows * cols)
            .map(|i| {
                [
                    (i % cols) as f32,
                    (i / cols) as f32,
                    10.0 * (i % cols) as f32,
                ]
            })
            .collect();
        let s = 1.0 / 101f32.sqrt();
        let steep_n = vec![[10.0 * s, 0.0, -s]; rows * cols];
        let steep_d: Vec<f32> = steep.iter().map(|p| p[2]).collect();
        let m = organized_edges(&steep, &steep_n, &steep_d, rows, cols, 5.0, 0.5, false).unwrap();
        assert!(!m.iter().any(|&e| e), "a steep face is not an edge");
        assert!(organized_edges(&pts, &nrm, &depth[1..], rows, cols, 5.0, 0.5, false).is_err());
        assert!(organized_edges(&pts, &nrm, &depth, rows, cols, 0.0, 0.5, false).is_err());
    }

    #[test]
    fn organized_plane_normals_face_viewpoint() {
        let (rows, cols) = (20, 30);
        let grid: Vec<Vec3> = (0..rows * cols)
            .map(|i| {
                let (r, c) = (i / cols, i % cols);
                if r == 5 && c == 5 {
                    [f32::NAN; 3]
                } else {
                    [c as f32, r as f32, 100.0 + 0.5 * c as f32]
                }
            })
            .collect();
        let n = normals_organized(&grid, rows, cols, 2, 5.0, [0.0, 0.0, 0.0]).unwrap();
        let expect = normalize([0.5, 0.0, -1.0]).unwrap();
        for (i, v) in n.iter().enumerate() {
            if i == 5 * cols + 5 {
                assert!(v[0].is_nan());
            } else {
                assert!(dot(*v, expect) > 0.9999, "{i}: {v:?}");
            }
        }
    }

    #[test]
    fn tangents_follow_a_line_and_drop_blobs() {
        let mut pts: Vec<Vec3> = (0..50).map(|i| [i as f32, 2.0 * i as f32, 0.0]).collect();
        // A compact blob far away: no line.
        for i in 0..5 {
            for j in 0..5 {
                pts.push([1000.0 + i as f32, 1000.0 + j as f32, 0.0]);
            }
        }
        let (idx, t) = tangents(
            &pts,
            &TangentParams {
                k: 10,
                inlier_distance: 0.2,
                min_inlier_fraction: 0.7,
            },
        )
        .unwrap();
        let line = normalize([1.0, 2.0, 0.0]).unwrap();
        assert!(idx.iter().all(|&i| i < 50));
        assert!(idx.len() >= 48);
        for d in t {
            assert!(dot(d, line).abs() > 0.9999);
        }
    }
}

/// Same-surface normalised Gaussian average of a depth map (`rows` x `cols`, NaN = no data),
/// the lateral resolution of a window-matching 3D sensor: each pixel averages the neighbours
/// within `2 * sigma_px` whose depth lies within `step` of its local tangent plane (slope from
/// its direct neighbours on the same surface), weighted by a Gaussian of `sigma_px`. A pixel without data gets
/// a value when at least `min_support` of its window (Gaussian weight) has data.
pub fn window_average_depth(
    depth: &[f32],
    rows: usize,
    cols: usize,
    sigma_px: f32,
    step: f32,
    min_support: f32,
) -> Result<Vec<f32>> {
    if rows.checked_mul(cols) != Some(depth.len()) {
        return Err(invalid(
            "depth",
            format!("expected {rows} x {cols} values, got {}", depth.len()),
        ));
    }
    if !(sigma_px.is_finite() && sigma_px > 0.0 && step.is_finite() && step > 0.0) {
        return Err(invalid("sigma_px", "sigma_px and step must be positive"));
    }
    let r = (2.0 * sigma_px).ceil() as isize;
    // The Gaussian is separable: w(dy, dx) = g(dy) g(dx).
    let g: Vec<f64> = (-r..=r)
        .map(|d| (-((d * d) as f64) / (2.0 * (sigma_px as f64).powi(2))).exp())
        .collect();
    let total: f64 = g.iter().sum::<f64>().powi(2);
    let at = |y: isize, x: isize| -> Option<f64> {
        if y < 0 || x < 0 || y >= rows as isize || x >= cols as isize {
            return None;
        }
        let v = depth[y as usize * cols + x as usize];
        v.is_finite().then_some(v as f64)
    };
    // Pass 1: plain window average and its support, as two 1-D passes over (value, weight).
    let along_rows: Vec<(f64, f64)> = (0..rows * cols)
        .into_par_iter()
        .map(|i| {
            let (y, x) = (i / cols, (i % cols) as isize);
            let row = &depth[y * cols..(y + 1) * cols];
            let (lo, hi) = ((x - r).max(0), (x + r).min(cols as isize - 1));
            let (mut num, mut den) = (0.0, 0.0);
            for xx in lo..=hi {
                let v = row[xx as usize];
                if v.is_finite() {
                    let w = g[(xx - x + r) as usize];
                    num += w * v as f64;
                    den += w;
                }
            }
            (num, den)
        })
        .collect();
    let plain: Vec<(f64, f64)> = (0..rows * cols)
        .into_par_iter()
        .map(|i| {
            let (y, x) = ((i / cols) as isize, i % cols);
            let (lo, hi) = ((y - r).max(0), (y + r).min(rows as isize - 1));
            let (mut num, mut den) = (0.0, 0.0);
            for yy in lo..=hi {
                let (n, d) = along_rows[yy as usize * cols + x];
                let w = g[(yy - y + r) as usize];
                num += w * n;
                den += w * d;
            }
            (if den > 0.0 { num / den } else { f64::NAN }, den)
        })
        .collect();
    let step = step as f64;
    // Slope from the direct neighbours that lie on the centre's surface: central difference
    // when both do, one-sided when one does, flat otherwise.
    let slope = |y: isize, x: isize, centre: f64, dy: isize, dx: isize| -> f64 {
        let near = |v: Option<f64>| v.filter(|v| (v - centre).abs() <= step);
        match (near(at(y - dy, x - dx)), near(at(y + dy, x + dx))) {
            (Some(a), Some(b)) => (b - a) / 2.0,
            (None, Some(b)) => b - centre,
            (Some(a), None) => centre - a,
            (None, None) => 0.0,
        }
    };
    // Depth range (min, max) of the valid values in each window, by two 1-D passes.
    let range_rows: Vec<(f32, f32)> = (0..rows * cols)
        .into_par_iter()
        .map(|i| {
            let (y, x) = (i / cols, (i % cols) as isize);
            let row = &depth[y * cols + (x - r).max(0) as usize
                ..=y * cols + (x + r).min(cols as isize - 1) as usize];
            row.iter()
                .filter(|v| v.is_finite())
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
                    (lo.min(v), hi.max(v))
                })
        })
        .collect();
    let window_range = |y: isize, x: isize| -> f32 {
        let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
        for yy in (y - r).max(0)..=(y + r).min(rows as isize - 1) {
            let (a, b) = range_rows[yy as usize * cols + x as usize];
            lo = lo.min(a);
            hi = hi.max(b);
        }
        hi - lo
    };
    // Pass 2: the same window over the neighbours within `step` of the centre's tangent plane.
    const HOLE: f32 = 1e30;
    let filled: Vec<f32> = depth
        .iter()
        .map(|&v| if v.is_finite() { v } else { HOLE })
        .collect();
    let g32: Vec<f32> = g.iter().map(|&w| w as f32).collect();
    Ok((0..rows * cols)
        .into_par_iter()
        .map(|i| {
            let (y, x) = ((i / cols) as isize, (i % cols) as isize);
            let own = depth[i];
            let (p, support) = plain[i];
            if !own.is_finite() && support / total < min_support as f64 {
                return f32::NAN;
            }
            let centre = if own.is_finite() { own as f64 } else { p };
            if !centre.is_finite() {
                return f32::NAN;
            }
            let (gy, gx) = (slope(y, x, centre, 1, 0), slope(y, x, centre, 0, 1));
            // When no value in the window can leave the plane band (the centre is one of
            // them), every valid neighbour counts and the answer is the plain average.
            if own.is_finite()
                && (window_range(y, x) as f64) + (gx.abs() + gy.abs()) * r as f64 <= step
            {
                return p as f32;
            }
            let (x_lo, x_hi) = (
                (x - r).max(0) as usize,
                (x + r).min(cols as isize - 1) as usize,
            );
            // f32 and branch-free (the compiler vectorises it); holes hold a far sentinel, so
            // they fail the plane test and add 0 * finite.
            let (centre32, gx32, step32) = (centre as f32, gx as f32, step as f32);
            let (mut num, mut den) = (0.0f32, 0.0f32);
            for yy in (y - r).max(0)..=(y + r).min(rows as isize - 1) {
                let dy = yy - y;
                let wy = g32[(dy + r) as usize];
                let row = &filled[yy as usize * cols + x_lo..=yy as usize * cols + x_hi];
                let gxs = &g32[(x_lo as isize - x + r) as usize..];
                let plane0 = centre32 + gy as f32 * dy as f32 + gx32 * (x_lo as isize - x) as f32;
                for (k, (&v, &wx)) in row.iter().zip(gxs).enumerate() {
                    let plane = plane0 + gx32 * k as f32;
                    let keep = ((v - plane).abs() <= step32) as u32 as f32;
                    let w = wy * wx * keep;
                    num += w * v;
                    den += w;
                }
            }
            if den > 0.0 {
                num / den
            } else {
                f32::NAN
            }
        })
        .collect())
}

#[cfg(test)]
mod window_tests {
    use super::*;

    #[test]
    fn window_average_blurs_a_thin_ridge_but_keeps_a_big_step() {
        let (rows, cols) = (40, 60);
        let d: Vec<f32> = (0..rows * cols)
            .map(|i| {
                let x = i % cols;
                let base = if x < 30 { 1000.0 } else { 950.0 };
                if x == 15 || x == 16 {
                    base - 3.0
                } else if i / cols == 5 && x == 45 {
                    f32::NAN
                } else {
                    base
                }
            })
            .collect();
        let out = window_average_depth(&d, rows, cols, 3.0, 15.0, 0.6).unwrap();
        let row = 20 * cols;
        assert!(
            1000.0 - out[row + 15] < 1.5,
            "ridge kept {}",
            1000.0 - out[row + 15]
        );
        assert!((out[row + 28] - 1000.0).abs() < 0.01 && (out[row + 31] - 950.0).abs() < 0.01);
        assert!(
            (out[5 * cols + 45] - 950.0).abs() < 0.01,
            "small hole closes"
        );
    }
}

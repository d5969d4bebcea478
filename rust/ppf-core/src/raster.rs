//! Z-buffer rasterisation as a candidate finder for rays that share one origin (a camera's
//! pixel rays, or shadow rays from a point light to many surface points).
//!
//! Casting a million rays through a BVH costs ~1 s on two cores; rasterising the scene once
//! onto a grid of directions around the common origin costs a few tens of ms. Each ray then
//! takes the triangles stored in the 2 x 2 grid cells whose centres surround its direction (the
//! 3 x 3 around it where those differ) as candidates and intersects them exactly, so depths and
//! normals are those of the ray cast, not of the grid. The caller ([`crate::raycast`]) asks the
//! BVH instead when the neighbourhood holds triangles but none is hit (geometry finer than a
//! cell), or when the hit lies clearly behind the nearest depth stored around the ray (a sliver
//! in front may fall between cell centres).

use crate::geometry::{cross, dot, sub, Vec3};
use rayon::prelude::*;

/// Largest angle between a ray and the grid axis the projection handles (the grid plane is
/// perpendicular to the axis, so directions near 90 degrees would stretch it without bound).
const MAX_OFF_AXIS_COS: f32 = 0.17; // about 80 degrees
/// Grid cells per ray: about one cell per camera pixel.
const CELLS_PER_RAY: f32 = 1.0;
const MAX_GRID_SIDE: usize = 8192;
const NO_TRIANGLE: u32 = u32::MAX;
/// A hit deeper than the nearest depth around its ray by this fraction is checked with the BVH.
const HIDDEN_MARGIN: f32 = 1e-2;
/// Rows of cells per parallel work item.
const BAND_ROWS: usize = 16;

/// A regular grid on the plane z = 1 of a frame centred on the common origin.
struct Grid {
    origin: Vec3,
    /// Rows: the frame's x, y and z (axis) directions in world coordinates.
    frame: [Vec3; 3],
    x0: f32,
    y0: f32,
    cell: f32,
    width: usize,
    height: usize,
}

impl Grid {
    fn to_frame(&self, p: Vec3) -> Vec3 {
        let q = sub(p, self.origin);
        [
            dot(self.frame[0], q),
            dot(self.frame[1], q),
            dot(self.frame[2], q),
        ]
    }

    /// Grid coordinates (continuous, in cells) of a world direction, if it points forward.
    fn cell_of(&self, d: Vec3) -> Option<(f32, f32)> {
        let z = dot(self.frame[2], d);
        if z <= 0.0 {
            return None;
        }
        Some((
            (dot(self.frame[0], d) / z - self.x0) / self.cell,
            (dot(self.frame[1], d) / z - self.y0) / self.cell,
        ))
    }

    /// A grid covering all `directions` (unit), or `None` when they spread too far off axis.
    fn around(origin: Vec3, directions: &[Vec3]) -> Option<Grid> {
        if directions.is_empty() {
            return None;
        }
        let mean = directions
            .par_iter()
            .fold(
                || [0.0f64; 3],
                |m, d| [m[0] + d[0] as f64, m[1] + d[1] as f64, m[2] + d[2] as f64],
            )
            .reduce(|| [0.0; 3], |a, b| [a[0] + b[0], a[1] + b[1], a[2] + b[2]]);
        let n = (mean[0] * mean[0] + mean[1] * mean[1] + mean[2] * mean[2]).sqrt();
        if n < 1e-9 {
            return None;
        }
        let axis = [
            (mean[0] / n) as f32,
            (mean[1] / n) as f32,
            (mean[2] / n) as f32,
        ];
        let helper = if axis[0].abs() < 0.9 {
            [1.0, 0.0, 0.0]
        } else {
            [0.0, 1.0, 0.0]
        };
        let x = crate::geometry::normalize(cross(helper, axis))?;
        let y = cross(axis, x);
        // Bounding box of the projected directions; None when one is too far off axis.
        let bounds = directions
            .par_iter()
            .map(|d| {
                let z = dot(axis, *d);
                (z >= MAX_OFF_AXIS_COS).then(|| {
                    let p = [dot(x, *d) / z, dot(y, *d) / z];
                    (p, p)
                })
            })
            .reduce(
                || Some(([f32::INFINITY; 2], [f32::NEG_INFINITY; 2])),
                |a, b| {
                    let ((alo, ahi), (blo, bhi)) = (a?, b?);
                    Some((
                        [alo[0].min(blo[0]), alo[1].min(blo[1])],
                        [ahi[0].max(bhi[0]), ahi[1].max(bhi[1])],
                    ))
                },
            );
        let (lo, hi) = bounds?;
        let area = ((hi[0] - lo[0]) * (hi[1] - lo[1])).max(1e-12);
        let mut cell = (area / (CELLS_PER_RAY * directions.len() as f32)).sqrt();
        let longest = (hi[0] - lo[0]).max(hi[1] - lo[1]);
        cell = cell.max(longest / (MAX_GRID_SIDE - 4) as f32).max(1e-7);
        // Two cells of margin so every ray has its full neighbourhood.
        let width = ((hi[0] - lo[0]) / cell).ceil() as usize + 4;
        let height = ((hi[1] - lo[1]) / cell).ceil() as usize + 4;
        Some(Grid {
            origin,
            frame: [x, y, axis],
            x0: lo[0] - 2.0 * cell,
            y0: lo[1] - 2.0 * cell,
            cell,
            width,
            height,
        })
    }
}

/// Nearest triangle per grid cell (by depth along the cell centre's ray) and that depth.
pub(crate) struct CandidateMap {
    grid: Grid,
    triangle: Vec<u32>,
    depth: Vec<f32>,
}

/// A triangle in the grid's frame, clipped to the front of the origin and projected.
struct ScreenTriangle {
    id: u32,
    /// Projected corners in cell units.
    corners: [[f32; 2]; 3],
    /// Plane of the (unclipped) triangle in the frame: normal . p = offset.
    normal: Vec3,
    offset: f32,
}

/// Keeps the part of a triangle (frame coordinates) in front of z = `near`: 0, 1 or 2
/// triangles, the first `n` of the array (no allocation: this runs for every triangle).
fn clip_near(t: [Vec3; 3], near: f32) -> ([[Vec3; 3]; 2], usize) {
    let inside = t.map(|p| p[2] >= near);
    match inside.iter().filter(|&&b| b).count() {
        3 => return ([t, t], 1),
        0 => return ([t, t], 0),
        _ => {}
    }
    // One plane cuts a triangle into a triangle or a quad (at most 4 corners).
    let mut poly = [[0.0f32; 3]; 4];
    let mut n = 0;
    for i in 0..3 {
        let (a, b) = (t[i], t[(i + 1) % 3]);
        if inside[i] {
            poly[n] = a;
            n += 1;
        }
        if inside[i] != inside[(i + 1) % 3] {
            let s = (near - a[2]) / (b[2] - a[2]);
            poly[n] = [a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]), near];
            n += 1;
        }
    }
    (
        [[poly[0], poly[1], poly[2]], [poly[0], poly[2], poly[3]]],
        n - 2,
    )
}

impl CandidateMap {
    /// Rasterises `triangles` onto a grid covering `directions` from `origin`; `None` when the
    /// directions spread too far for one planar grid.
    pub(crate) fn build(
        vertices: &[Vec3],
        triangles: &[[u32; 3]],
        origin: Vec3,
        directions: &[Vec3],
    ) -> Option<CandidateMap> {
        let grid = Grid::around(origin, directions)?;
        let local: Vec<Vec3> = vertices.par_iter().map(|&v| grid.to_frame(v)).collect();
        let scale = local
            .iter()
            .map(|p| p[2].abs())
            .fold(0.0f32, f32::max)
            .max(1e-6);
        let near = 1e-5 * scale;
        let screen: Vec<ScreenTriangle> = triangles
            .par_iter()
            .enumerate()
            .flat_map_iter(|(id, t)| {
                let tri = [
                    local[t[0] as usize],
                    local[t[1] as usize],
                    local[t[2] as usize],
                ];
                let normal = cross(sub(tri[1], tri[0]), sub(tri[2], tri[0]));
                let offset = dot(normal, tri[0]);
                let g = &grid;
                let (parts, n) = clip_near(tri, near);
                parts.into_iter().take(n).map(move |c| ScreenTriangle {
                    id: id as u32,
                    corners: c
                        .map(|p| [(p[0] / p[2] - g.x0) / g.cell, (p[1] / p[2] - g.y0) / g.cell]),
                    normal,
                    offset,
                })
            })
            .collect();
        // Bin triangles by the bands of rows they touch; bands are then filled in parallel,
        // each by one thread, so the result does not depend on the thread count.
        let n_bands = grid.height.div_ceil(BAND_ROWS);
        let mut bands: Vec<Vec<u32>> = vec![Vec::new(); n_bands];
        for (i, s) in screen.iter().enumerate() {
            let ys = s.corners.map(|c| c[1]);
            let lo = ys.iter().cloned().fold(f32::INFINITY, f32::min);
            let hi = ys.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
            if !(hi >= 0.0 && lo < grid.height as f32) {
                continue;
            }
            let b0 = (lo.max(0.0) as usize) / BAND_ROWS;
            let b1 = ((hi.min(grid.height as f32 - 1.0)) as usize) / BAND_ROWS;
            for band in &mut bands[b0..=b1] {
                band.push(i as u32);
            }
        }
        let mut triangle = vec![NO_TRIANGLE; grid.width * grid.height];
        let mut depth = vec![f32::INFINITY; grid.width * grid.height];
        let width = grid.width;
        triangle
            .par_chunks_mut(BAND_ROWS * width)
            .zip(depth.par_chunks_mut(BAND_ROWS * width))
            .zip(bands.par_iter())
            .enumerate()
            .for_each(|(b, ((cells, depths), members))| {
                let row0 = b * BAND_ROWS;
                let rows = cells.len() / width;
                for &m in members {
                    raster_one(&screen[m as usize], &grid, row0, rows, cells, depths);
                }
            });
        Some(CandidateMap {
            grid,
            triangle,
            depth,
        })
    }

    /// Distinct triangles stored in the 2 x 2 cells whose centres surround direction `d`;
    /// where those differ (an outline or a crease passes), the 3 x 3 cells around it, so a
    /// corner of an outline that falls between cell centres is still found.
    pub(crate) fn candidates(&self, d: Vec3) -> Candidates {
        let mut out = Candidates {
            ids: [NO_TRIANGLE; 9],
            len: 0,
            nearest_depth: f32::INFINITY,
        };
        let Some((cx, cy)) = self.grid.cell_of(d) else {
            return out;
        };
        // Cell (i, j) has its centre at (i + 0.5, j + 0.5).
        let (fx, fy) = (cx - 0.5, cy - 0.5);
        if !(fx >= 1.0 && fy >= 1.0) {
            return out;
        }
        let (i, j) = (fx as usize, fy as usize);
        let w = self.grid.width;
        if i + 2 >= w || j + 2 >= self.grid.height {
            return out;
        }
        for y in j..=j + 1 {
            for &t in &self.triangle[y * w + i..y * w + i + 2] {
                out.add(t);
            }
        }
        if out.len > 1 {
            // The 3 x 3 cells around the one that holds the ray.
            let (ci, cj) = (cx as usize, cy as usize);
            for y in cj - 1..=cj + 1 {
                let row = y * w + ci - 1..=y * w + ci + 1;
                for &t in &self.triangle[row.clone()] {
                    out.add(t);
                }
                for &z in &self.depth[row] {
                    out.nearest_depth = out.nearest_depth.min(z);
                }
            }
        }
        out
    }
}

/// Up to 9 distinct triangle ids, and where they came from a 3 x 3 block, the nearest depth
/// stored in it.
pub(crate) struct Candidates {
    ids: [u32; 9],
    len: usize,
    nearest_depth: f32,
}

impl Candidates {
    fn add(&mut self, t: u32) {
        if t != NO_TRIANGLE && !self.ids[..self.len].contains(&t) {
            self.ids[self.len] = t;
            self.len += 1;
        }
    }

    pub(crate) fn ids(&self) -> &[u32] {
        &self.ids[..self.len]
    }

    /// Whether a hit at `distance` along `d` lies clearly behind the nearest surface stored
    /// around the ray: then a sliver in front may have slipped between the cell centres.
    pub(crate) fn hit_may_be_hidden(&self, map: &CandidateMap, d: Vec3, distance: f32) -> bool {
        let z = distance * dot(map.grid.frame[2], d);
        z > self.nearest_depth * (1.0 + HIDDEN_MARGIN)
    }
}

/// Writes one triangle into the rows `row0..row0 + rows` of the grid: every cell whose centre
/// it covers and where it is nearer than what is there (ties to the lower triangle id). A
/// triangle that covers no cell centre still claims the cell of its first corner, so small
/// triangles stay findable.
fn raster_one(
    s: &ScreenTriangle,
    grid: &Grid,
    row0: usize,
    rows: usize,
    cells: &mut [u32],
    depth: &mut [f32],
) {
    let width = grid.width;
    // Depth along the ray through grid point (x, y): offset / (normal . (X, Y, 1)), where the
    // denominator is linear in x and y.
    let [n0, n1, n2] = s.normal;
    let den_at =
        |x: f32, y: f32| n0 * (grid.x0 + x * grid.cell) + n1 * (grid.y0 + y * grid.cell) + n2;
    let mut store = |k: usize, den: f32| {
        let z = s.offset / den;
        if z > 0.0 && (z < depth[k] || (z == depth[k] && s.id < cells[k])) {
            depth[k] = z;
            cells[k] = s.id;
        }
    };
    let [a, b, c] = s.corners;
    let area = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
    let mut covered_any = false;
    if area.abs() > 1e-12 {
        let sign = area.signum();
        let ymin = a[1].min(b[1]).min(c[1]).max(row0 as f32);
        let ymax = a[1].max(b[1]).max(c[1]).min((row0 + rows) as f32);
        let (j0, j1) = (
            (ymin - 0.5).ceil().max(row0 as f32) as i64,
            (ymax - 0.5).floor() as i64,
        );
        let edges = [(a, b), (b, c), (c, a)];
        for j in j0..=j1.min((row0 + rows) as i64 - 1) {
            let y = j as f32 + 0.5;
            // Each edge function is A + B x on this row; the covered x form one interval.
            let (mut lo, mut hi) = (0.5f32, width as f32 - 0.5);
            for (p, q) in edges {
                let a_e = sign * ((q[0] - p[0]) * (y - p[1]) + (q[1] - p[1]) * p[0]);
                let b_e = -sign * (q[1] - p[1]);
                if b_e > 0.0 {
                    lo = lo.max(-a_e / b_e);
                } else if b_e < 0.0 {
                    hi = hi.min(-a_e / b_e);
                } else if a_e < 0.0 {
                    hi = f32::NEG_INFINITY;
                }
            }
            if lo.partial_cmp(&hi) == Some(std::cmp::Ordering::Greater)
                || lo.is_nan()
                || hi.is_nan()
            {
                continue;
            }
            let (i0, i1) = ((lo - 0.5).ceil() as usize, (hi - 0.5).floor() as usize);
            let row = (j as usize - row0) * width;
            let den0 = den_at(0.5, y);
            let step = n0 * grid.cell;
            for i in i0..=i1.min(width - 1) {
                covered_any = true;
                store(row + i, den0 + step * i as f32);
            }
        }
    }
    if !covered_any && a[0] >= 0.0 && a[1] >= row0 as f32 && a[1] < (row0 + rows) as f32 {
        let (i, j) = (a[0] as usize, a[1] as usize);
        if i < width {
            store((j - row0) * width + i, den_at(a[0], a[1]));
        }
    }
}

/// A triangle prepared for ray tests: a corner, the two edges from it, and its unit normal.
#[derive(Clone, Copy, Debug)]
pub(crate) struct PreparedTriangle {
    p0: Vec3,
    e1: Vec3,
    e2: Vec3,
    pub(crate) normal: Vec3,
}

impl PreparedTriangle {
    pub(crate) fn new(p: [Vec3; 3]) -> Self {
        let (e1, e2) = (sub(p[1], p[0]), sub(p[2], p[0]));
        PreparedTriangle {
            p0: p[0],
            e1,
            e2,
            normal: crate::geometry::normalize(cross(e1, e2)).unwrap_or([f32::NAN; 3]),
        }
    }

    /// Distance along unit ray `(o, d)` to the triangle (Moller-Trumbore; edges inclusive, so
    /// a ray through a shared edge hits one of its two triangles).
    #[inline]
    pub(crate) fn hit(&self, o: Vec3, d: Vec3) -> Option<f32> {
        let h = cross(d, self.e2);
        let det = dot(self.e1, h);
        if det.abs() < 1e-20 {
            return None;
        }
        let inv = 1.0 / det;
        let t0 = sub(o, self.p0);
        let u = dot(t0, h) * inv;
        const EPS: f32 = 1e-6;
        if !(-EPS..=1.0 + EPS).contains(&u) {
            return None;
        }
        let q = cross(t0, self.e1);
        let w = dot(d, q) * inv;
        if w < -EPS || u + w > 1.0 + EPS {
            return None;
        }
        let t = dot(self.e2, q) * inv;
        (t > 0.0).then_some(t)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clipping_at_the_near_plane_keeps_the_front_part() {
        let t = [[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, -1.0]];
        let (parts, n) = clip_near(t, 0.5);
        assert_eq!(n, 2, "one corner behind: a quad, two triangles");
        assert!(parts[..n].iter().flatten().all(|p| p[2] >= 0.5 - 1e-6));
        let t = [[0.0, 0.0, 1.0], [1.0, 0.0, -1.0], [0.0, 1.0, -1.0]];
        let (parts, n) = clip_near(t, 0.5);
        assert_eq!(n, 1, "two corners behind: one triangle");
        assert!(parts[0].iter().all(|p| p[2] >= 0.5 - 1e-6));
        assert_eq!(clip_near(t.map(|p| [p[0], p[1], -2.0]), 0.5).1, 0);
        assert_eq!(clip_near(t.map(|p| [p[0], p[1], 2.0]), 0.5).1, 1);
    }
}

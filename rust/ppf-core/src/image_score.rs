//! How well a pose explains the 2D image's edges: the second stage's score in the image,
//! where the camera resolves thin features (ridges, holes) that the sensor's depth blurs.

use crate::error::{invalid, Result};
use crate::geometry::Pose;
use crate::model::PpfModel;
use nalgebra::Point3;
use rayon::prelude::*;

/// A calibrated camera: pinhole intrinsics and OpenCV's distortion (k1, k2, p1, p2, k3).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub dist: [f64; 5],
}

impl Camera {
    /// Pixel position of a camera-frame point in front of the camera (as `cv2.projectPoints`).
    #[inline]
    pub fn project(&self, p: &Point3<f64>) -> [f64; 2] {
        let (x, y) = (p.x / p.z, p.y / p.z);
        let [k1, k2, p1, p2, k3] = self.dist;
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        [self.fx * xd + self.cx, self.fy * yd + self.cy]
    }
}

/// An image's edge map and, per pixel, the distance (px) to the nearest edge pixel; row-major.
pub struct EdgeImage<'a> {
    pub width: usize,
    pub height: usize,
    pub edges: &'a [bool],
    pub distance: &'a [f32],
}

impl EdgeImage<'_> {
    fn check(&self) -> Result<()> {
        let n = self.width * self.height;
        if n == 0 || self.edges.len() != n || self.distance.len() != n {
            return Err(invalid(
                "edges",
                format!(
                    "edge map and distance map must both be {} x {} pixels",
                    self.height, self.width
                ),
            ));
        }
        Ok(())
    }
}

/// Scores in [0, 1] of the part at each of `poses` (model -> camera), each the mean of
///
/// - the share of the seen view's edge points (the appearance model whose viewpoint is
///   nearest the camera's) that project within `tolerance_px` of an edge pixel, and
/// - the share of edge pixels inside the part's projected outline (the convex hull of the
///   projected points, less a border band of `ceil(tolerance_px) + 2` px) that lie within
///   `ceil(tolerance_px)` px (chessboard distance) of a projected edge point.
///
/// The second term tells a plate lying ridges up from one turned over: both explain the
/// outline, but only one explains the ridges seen on its face. A pose with fewer than three
/// points in front of the camera and inside the image scores 0; one with no edge pixel inside
/// its outline scores the first term alone.
pub fn edge_scores(
    model: &PpfModel,
    poses: &[Pose],
    camera: &Camera,
    image: &EdgeImage,
    tolerance_px: f32,
) -> Result<Vec<f32>> {
    image.check()?;
    if !(tolerance_px.is_finite() && tolerance_px >= 0.0) {
        return Err(invalid(
            "tolerance_px",
            format!("must be a distance >= 0, got {tolerance_px}"),
        ));
    }
    Ok(poses
        .par_iter()
        .map(|pose| score_one(model, pose, camera, image, tolerance_px))
        .collect())
}

fn score_one(
    model: &PpfModel,
    pose: &Pose,
    camera: &Camera,
    image: &EdgeImage,
    tolerance_px: f32,
) -> f32 {
    let ids = &model.views[model.seen_view(pose) as usize];
    let (w, h) = (image.width as i64, image.height as i64);
    let mut front = 0usize;
    let mut uv: Vec<[i64; 2]> = Vec::with_capacity(ids.len());
    for &i in ids {
        let [x, y, z] = model.points[i as usize];
        let q = pose.transform_point(&Point3::new(x as f64, y as f64, z as f64));
        if q.z <= 0.0 {
            continue;
        }
        front += 1;
        let [u, v] = camera.project(&q);
        let (u, v) = (u.round(), v.round());
        if u >= 0.0 && v >= 0.0 && u < w as f64 && v < h as f64 {
            uv.push([u as i64, v as i64]);
        }
    }
    if front < 3 || uv.len() < 3 {
        return 0.0;
    }
    let at = |u: i64, v: i64| (v * w + u) as usize;
    let near = uv
        .iter()
        .filter(|p| image.distance[at(p[0], p[1])] <= tolerance_px)
        .count();
    let precision = near as f32 / ids.len() as f32;

    // Coverage inside the outline, on a crop around the projection.
    // No window needs to reach beyond the image (and a huge tolerance must not overflow).
    let reach = (tolerance_px.ceil() as i64).min(w.max(h));
    let pad = reach + 2;
    let (mut x0, mut y0, mut x1, mut y1) = (i64::MAX, i64::MAX, i64::MIN, i64::MIN);
    for p in &uv {
        x0 = x0.min(p[0]);
        y0 = y0.min(p[1]);
        x1 = x1.max(p[0]);
        y1 = y1.max(p[1]);
    }
    let (x0, y0) = ((x0 - pad).max(0), (y0 - pad).max(0));
    let (x1, y1) = ((x1 + pad + 1).min(w), (y1 + pad + 1).min(h));
    let hull = convex_hull(&uv);
    if hull.len() < 3 {
        return precision;
    }
    let cw = (x1 - x0) as usize;
    let mut drawn = vec![false; cw * (y1 - y0) as usize];
    for p in &uv {
        drawn[(p[1] - y0) as usize * cw + (p[0] - x0) as usize] = true;
    }
    let (mut interior, mut explained) = (0usize, 0usize);
    for y in y0..y1 {
        for x in x0..x1 {
            if !image.edges[at(x, y)] {
                continue;
            }
            // Inside the hull less its border band: the (2 pad + 1)^2 square around the pixel,
            // clipped to the crop, lies in the hull; a convex hull holds a square when it
            // holds its four corners.
            let (xa, xb) = ((x - pad).max(x0), (x + pad).min(x1 - 1));
            let (ya, yb) = ((y - pad).max(y0), (y + pad).min(y1 - 1));
            if ![[xa, ya], [xb, ya], [xa, yb], [xb, yb]]
                .iter()
                .all(|c| in_convex(&hull, *c))
            {
                continue;
            }
            interior += 1;
            let hit = ((y - reach).max(y0)..=(y + reach).min(y1 - 1)).any(|yy| {
                ((x - reach).max(x0)..=(x + reach).min(x1 - 1))
                    .any(|xx| drawn[(yy - y0) as usize * cw + (xx - x0) as usize])
            });
            explained += hit as usize;
        }
    }
    if interior == 0 {
        return precision;
    }
    0.5 * (precision + explained as f32 / interior as f32)
}

fn cross(o: [i64; 2], a: [i64; 2], b: [i64; 2]) -> i64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

/// Convex hull of integer points, counter-clockwise (in x-right, y-up terms), without
/// collinear points (Andrew's monotone chain).
fn convex_hull(points: &[[i64; 2]]) -> Vec<[i64; 2]> {
    let mut p = points.to_vec();
    p.sort_unstable();
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    // The lower chain left to right, then the upper one right to left; each drops its last
    // point, the next chain's first.
    let mut hull: Vec<[i64; 2]> = Vec::with_capacity(2 * p.len());
    chain(p.iter().copied(), &mut hull);
    chain(p.iter().rev().copied(), &mut hull);
    hull
}

/// Appends one monotone chain of sorted points to `hull`, keeping only left turns.
fn chain(points: impl Iterator<Item = [i64; 2]>, hull: &mut Vec<[i64; 2]>) {
    let start = hull.len();
    for q in points {
        while hull.len() >= start + 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0 {
            hull.pop();
        }
        hull.push(q);
    }
    hull.pop();
}

/// Whether pixel `q` is filled when the convex polygon `hull` (from [`convex_hull`]) is
/// rasterised with its outline: inside, or within half a pixel across an edge's minor axis
/// (the pixels a line drawn along the edge covers, as `cv2.fillConvexPoly` fills them).
fn in_convex(hull: &[[i64; 2]], q: [i64; 2]) -> bool {
    (0..hull.len()).all(|i| {
        let (a, b) = (hull[i], hull[(i + 1) % hull.len()]);
        let major = (b[0] - a[0]).abs().max((b[1] - a[1]).abs());
        2 * cross(a, b, q) >= -major
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hull_of_a_square_with_inner_and_edge_points() {
        let pts = [[0, 0], [4, 0], [4, 4], [0, 4], [2, 2], [2, 0], [1, 3]];
        let h = convex_hull(&pts);
        assert_eq!(h.len(), 4);
        assert!(in_convex(&h, [2, 2]) && in_convex(&h, [4, 2]) && in_convex(&h, [0, 0]));
        assert!(!in_convex(&h, [5, 2]) && !in_convex(&h, [-1, -1]) && !in_convex(&h, [2, -1]));
        // Half a pixel across a slanted edge still counts, as a drawn outline covers it.
        let tri = convex_hull(&[[0, 0], [10, 0], [0, 4]]);
        assert!(in_convex(&tri, [5, 2]) && !in_convex(&tri, [6, 3]));
        assert!(convex_hull(&[[1, 1], [2, 2], [3, 3]]).len() < 3);
    }

    #[test]
    fn projection_matches_opencv() {
        let cam = Camera {
            fx: 1000.0,
            fy: 900.0,
            cx: 640.0,
            cy: 512.0,
            dist: [0.1, -0.05, 0.001, -0.002, 0.01],
        };
        // cv2.projectPoints of the same points, camera and distortion.
        for (p, want) in [
            ([0.1, -0.2, 1.0], [740.307625, 331.311275]),
            ([-0.3, 0.25, 2.0], [489.23519324, 625.05073007]),
        ] {
            let [u, v] = cam.project(&Point3::new(p[0], p[1], p[2]));
            assert!(
                (u - want[0]).abs() < 1e-6 && (v - want[1]).abs() < 1e-6,
                "{u} {v}"
            );
        }
    }
}

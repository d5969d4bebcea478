//! How well a pose explains the 2D image's edges: the second stage's score in the image,
//! where the camera resolves thin features (ridges, holes) that the sensor's depth blurs.

use crate::error::{invalid, Result};
use crate::geometry::{Pose, Vec3};
use crate::icp::LinearRow;
use crate::model::PpfModel;
use nalgebra::{Matrix3, Point3, Translation3, Unit, UnitQuaternion, Vector3};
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
    let (cw, ch) = ((x1 - x0) as usize, (y1 - y0) as usize);
    // Per crop row, the pixels the hull holds (an interval: it is convex).
    let rows: Vec<(i64, i64)> = (y0..y1).map(|y| convex_row(&hull, y)).collect();
    let held = |x: i64, y: i64| {
        let (l, r) = rows[(y - y0) as usize];
        l <= x && x <= r
    };
    // Projected points per pixel of the crop, summed from its top left corner: the count
    // in any window is four reads.
    let mut drawn = vec![0u32; (cw + 1) * (ch + 1)];
    for p in &uv {
        drawn[((p[1] - y0) as usize + 1) * (cw + 1) + (p[0] - x0) as usize + 1] = 1;
    }
    for y in 1..=ch {
        for x in 1..=cw {
            let i = y * (cw + 1) + x;
            drawn[i] += drawn[i - 1] + drawn[i - cw - 1] - drawn[i - cw - 2];
        }
    }
    let window = |xa: i64, ya: i64, xb: i64, yb: i64| {
        let (xa, xb) = ((xa - x0) as usize, (xb - x0) as usize + 1);
        let (ya, yb) = ((ya - y0) as usize, (yb - y0) as usize + 1);
        drawn[yb * (cw + 1) + xb] + drawn[ya * (cw + 1) + xa]
            - drawn[ya * (cw + 1) + xb]
            - drawn[yb * (cw + 1) + xa]
    };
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
            if !(held(xa, ya) && held(xb, ya) && held(xa, yb) && held(xb, yb)) {
                continue;
            }
            interior += 1;
            let (wa, wb) = ((x - reach).max(x0), (x + reach).min(x1 - 1));
            let (va, vb) = ((y - reach).max(y0), (y + reach).min(y1 - 1));
            explained += (window(wa, va, wb, vb) > 0) as usize;
        }
    }
    if interior == 0 {
        return precision;
    }
    0.5 * (precision + explained as f32 / interior as f32)
}

/// Each of `poses` (model -> camera) moved in the image plane, by a turn about its line of
/// sight and a shift across it, until its seen view's edge points lie on the image's edges:
/// chamfer matching, each step a Gauss-Newton step of the points' distances to the nearest
/// edge pixel, measured down the distance map's slope (point to line: a point on a straight
/// edge pulls only across it). Points farther than `reach` (a fraction of D, in pixels at the
/// point's depth) from any edge pixel do not pull; weights fall with the distance. At most
/// `max_steps` steps; a pose with fewer than ten points that pull stays where it is.
///
/// A half-turned pose lands where the part's box puts it, often a few millimetres off the
/// instance it stands for (the pose it was turned from had slid to fit the wrong side):
/// unaligned, the right turn scores below a wrong one.
pub fn align_in_image(
    model: &PpfModel,
    poses: &[Pose],
    camera: &Camera,
    image: &EdgeImage,
    reach: f32,
    max_steps: usize,
) -> Result<Vec<Pose>> {
    image.check()?;
    if !(reach.is_finite() && reach > 0.0) {
        return Err(invalid(
            "reach",
            format!("must be a positive fraction of D, got {reach}"),
        ));
    }
    Ok(poses
        .par_iter()
        .map(|pose| align_one(model, pose, camera, image, reach, max_steps))
        .collect())
}

/// Fewer points than this that pull: the pose is left where it is.
const MIN_ALIGN_POINTS: usize = 10;
/// Pixels of edge distance at which a point's weight halves.
const ALIGN_WEIGHT_PX: f64 = 3.0;

/// One point that pulls: its pixel, the unit direction towards its nearest edge pixel, how
/// far that is (px), its weight, and the point in the camera frame.
struct Pull {
    uv: [f64; 2],
    towards: [f64; 2],
    distance: f64,
    weight: f64,
    q: Vector3<f64>,
}

/// How the image's edges pull the camera-frame point `q`: where it projects, the unit
/// direction (px) towards its nearest edge pixel, how far that is and the pull's weight.
/// None behind the camera, outside the image, farther than `reach_len` (model units, in
/// pixels at the point's depth) from any edge pixel, or where the distance map has no slope
/// (on an edge pixel, or on a ridge halfway between two edges: no direction to pull in).
fn edge_pull(camera: &Camera, image: &EdgeImage, q: &Point3<f64>, reach_len: f64) -> Option<Pull> {
    if q.z <= 0.0 {
        return None;
    }
    let (w, h) = (image.width as i64, image.height as i64);
    let dist = |u: i64, v: i64| {
        image.distance[(v.clamp(0, h - 1) * w + u.clamp(0, w - 1)) as usize] as f64
    };
    let [u, v] = camera.project(q);
    let (ui, vi) = (u.round() as i64, v.round() as i64);
    if ui < 0 || vi < 0 || ui >= w || vi >= h {
        return None;
    }
    let d = dist(ui, vi);
    if d > camera.fx * reach_len / q.z {
        return None;
    }
    // Sobel slope of the distance map: it points away from the nearest edge pixel.
    let gx = (dist(ui + 1, vi - 1) + 2.0 * dist(ui + 1, vi) + dist(ui + 1, vi + 1)
        - dist(ui - 1, vi - 1)
        - 2.0 * dist(ui - 1, vi)
        - dist(ui - 1, vi + 1))
        / 8.0;
    let gy = (dist(ui - 1, vi + 1) + 2.0 * dist(ui, vi + 1) + dist(ui + 1, vi + 1)
        - dist(ui - 1, vi - 1)
        - 2.0 * dist(ui, vi - 1)
        - dist(ui + 1, vi - 1))
        / 8.0;
    let g = gx.hypot(gy);
    if g <= 1e-3 {
        return None;
    }
    Some(Pull {
        uv: [u, v],
        towards: [-gx / g, -gy / g],
        distance: d,
        weight: 1.0 / (1.0 + d / ALIGN_WEIGHT_PX),
        q: q.coords,
    })
}

/// The image's edges as a term of the second stage's joint ICP (see `refine_poses`): each
/// edge point of the pose's seen view is pulled, in the image, onto the edge pixel nearest
/// where it projects (point to line, as in [`align_in_image`]), within `reach` (a fraction
/// of D). The camera resolves the outline and the thin features that the sensor's depth
/// blurs, so this pins a pose across its edges where the surface fit alone leaves it a few
/// degrees off. Each pull weighs `weight` (falling with its distance, as in the alignment)
/// against a surface row's 1, its residual measured in model units at the point's depth.
pub struct ImageTerm<'a> {
    pub camera: Camera,
    /// Sensor frame -> camera frame.
    pub cam_from_sensor: Pose,
    pub image: EdgeImage<'a>,
    pub reach: f32,
    pub weight: f64,
}

impl ImageTerm<'_> {
    pub fn check(&self) -> Result<()> {
        self.image.check()?;
        if !(self.reach.is_finite() && self.reach > 0.0) {
            return Err(invalid(
                "image_reach",
                format!("must be a positive fraction of D, got {}", self.reach),
            ));
        }
        if !(self.weight.is_finite() && self.weight > 0.0) {
            return Err(invalid(
                "image_weight",
                format!("must be positive and finite, got {}", self.weight),
            ));
        }
        Ok(())
    }

    /// Appends the pulls on `points` (model frame) at `pose` (model -> sensor) as rows of a
    /// joint ICP in the sensor frame.
    pub fn rows(&self, diameter: f32, points: &[Vec3], pose: &Pose, out: &mut Vec<LinearRow>) {
        let to_cam = self.cam_from_sensor * pose;
        let back = self.cam_from_sensor.rotation.inverse();
        let reach_len = (self.reach * diameter) as f64;
        let (fx, fy) = (self.camera.fx, self.camera.fy);
        for &[x, y, z] in points {
            let p = Point3::new(x as f64, y as f64, z as f64);
            let q = to_cam.transform_point(&p);
            let Some(pull) = edge_pull(&self.camera, &self.image, &q, reach_len) else {
                continue;
            };
            // The pinhole's pixel motion along `towards` per camera-frame motion of q:
            // moving q by s along its unit `g` moves the pixel by s |g| along `towards`.
            let [tu, tv] = pull.towards;
            let g = Vector3::new(
                fx * tu / q.z,
                fy * tv / q.z,
                -(fx * tu * q.x + fy * tv * q.y) / (q.z * q.z),
            );
            let norm = g.norm();
            if norm <= 0.0 {
                continue;
            }
            out.push(LinearRow {
                point: pose.transform_point(&p).coords,
                direction: back * (g / norm),
                residual: pull.distance / norm,
                weight: self.weight * pull.weight,
            });
        }
    }
}

fn align_one(
    model: &PpfModel,
    pose: &Pose,
    camera: &Camera,
    image: &EdgeImage,
    reach: f32,
    max_steps: usize,
) -> Pose {
    let ids = &model.views[model.seen_view(pose) as usize];
    let reach_len = (reach * model.diameter) as f64;
    let mut p = *pose;
    let mut pulls: Vec<Pull> = Vec::with_capacity(ids.len());
    for _ in 0..max_steps {
        pulls.clear();
        for &i in ids {
            let [x, y, z] = model.points[i as usize];
            let q = p.transform_point(&Point3::new(x as f64, y as f64, z as f64));
            if let Some(pull) = edge_pull(camera, image, &q, reach_len) {
                pulls.push(pull);
            }
        }
        if pulls.len() < MIN_ALIGN_POINTS {
            break;
        }
        // About the points' weighted centre, in 3D and where it projects.
        let total: f64 = pulls.iter().map(|a| a.weight).sum();
        let c = pulls.iter().map(|a| a.weight * a.q).sum::<Vector3<f64>>() / total;
        let m = camera.project(&Point3::from(c));
        // Gauss-Newton on (turn, shift u, shift v): each point's move along its direction
        // should cover its distance.
        let mut normal = Matrix3::<f64>::zeros();
        let mut rhs = Vector3::<f64>::zeros();
        for a in &pulls {
            let r = [a.uv[0] - m[0], a.uv[1] - m[1]];
            let j = Vector3::new(
                a.towards[1] * r[0] - a.towards[0] * r[1],
                a.towards[0],
                a.towards[1],
            );
            normal += a.weight * j * j.transpose();
            rhs += a.weight * a.distance * j;
        }
        // A touch of damping: points on one straight edge leave a move along it free.
        let damping = 1e-6 * normal.trace().max(1e-12);
        let Some(x) = (normal + Matrix3::identity() * damping)
            .cholesky()
            .map(|ch| ch.solve(&rhs))
        else {
            break;
        };
        let (turn, shift_px) = (x[0], [x[1], x[2]]);
        // In 3D: a turn about the line of sight through the centre (the image's rows and
        // columns are the camera's x and y), and a shift across it at the centre's depth.
        let shift = Vector3::new(
            shift_px[0] * c.z / camera.fx,
            shift_px[1] * c.z / camera.fy,
            0.0,
        );
        let step = Translation3::from(c + shift)
            * UnitQuaternion::from_axis_angle(&Unit::new_normalize(c), turn)
            * Translation3::from(-c);
        p = step * p;
        if turn.abs() < 1e-3 && shift_px[0].hypot(shift_px[1]) < 0.2 {
            break;
        }
    }
    p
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
#[cfg(test)]
fn in_convex(hull: &[[i64; 2]], q: [i64; 2]) -> bool {
    (0..hull.len()).all(|i| {
        let (a, b) = (hull[i], hull[(i + 1) % hull.len()]);
        let major = (b[0] - a[0]).abs().max((b[1] - a[1]).abs());
        2 * cross(a, b, q) >= -major
    })
}

/// The pixels of row `y` that [`in_convex`] holds, `(first, last)` (first > last when none):
/// each of its edge conditions, `2 cross(a, b, (x, y)) >= -major`, is linear in `x`.
fn convex_row(hull: &[[i64; 2]], y: i64) -> (i64, i64) {
    let (mut first, mut last) = (i64::MIN, i64::MAX);
    for i in 0..hull.len() {
        let (a, b) = (hull[i], hull[(i + 1) % hull.len()]);
        let major = (b[0] - a[0]).abs().max((b[1] - a[1]).abs());
        // 2 (b0 - a0)(y - a1) - 2 (b1 - a1)(x - a0) >= -major, as k x >= m.
        let k = -2 * (b[1] - a[1]);
        let m = -major - 2 * (b[0] - a[0]) * (y - a[1]) - 2 * (b[1] - a[1]) * a[0];
        match k.signum() {
            1 => first = first.max(m.div_euclid(k) + (m.rem_euclid(k) != 0) as i64),
            -1 => last = last.min((-m).div_euclid(-k)),
            _ if m > 0 => return (1, 0),
            _ => {}
        }
    }
    (first, last)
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

    /// The row intervals the score reads are the pixels `in_convex` holds, exactly.
    #[test]
    fn convex_rows_hold_what_in_convex_holds() {
        let mut s = 7u64;
        let mut rnd = move |n: i64| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 33) as i64 % n
        };
        for _ in 0..200 {
            let pts: Vec<[i64; 2]> = (0..3 + rnd(12))
                .map(|_| [rnd(60) - 10, rnd(40) - 5])
                .collect();
            let hull = convex_hull(&pts);
            if hull.len() < 3 {
                continue;
            }
            for y in -12..40 {
                let (first, last) = convex_row(&hull, y);
                for x in -15..55 {
                    assert_eq!(
                        first <= x && x <= last,
                        in_convex(&hull, [x, y]),
                        "{hull:?} {x} {y}"
                    );
                }
            }
        }
    }

    /// An L-shaped outline (a flat part's edges; no turn maps it onto itself) as a one-view
    /// boundary model, with its points 0.5 mm apart along each side.
    fn outline_model() -> PpfModel {
        let corners = [
            [0.0f32, 0.0],
            [40.0, 0.0],
            [40.0, 12.0],
            [12.0, 12.0],
            [12.0, 30.0],
            [0.0, 30.0],
        ];
        let (mut pts, mut dirs) = (vec![], vec![]);
        for k in 0..corners.len() {
            let (a, b) = (corners[k], corners[(k + 1) % corners.len()]);
            let len = (b[0] - a[0]).hypot(b[1] - a[1]);
            for s in 0..(2.0 * len) as usize {
                let t = s as f32 / (2.0 * len);
                pts.push([
                    a[0] + t * (b[0] - a[0]) - 15.0,
                    a[1] + t * (b[1] - a[1]) - 12.0,
                    0.0,
                ]);
                dirs.push([(b[0] - a[0]) / len, (b[1] - a[1]) / len, 0.0]);
            }
        }
        let params = crate::ModelParams {
            kind: crate::FeatureKind::Boundary,
            sampling_fraction: 0.02,
            ..Default::default()
        };
        PpfModel::build(&pts, &dirs, None, params, "mm").unwrap()
    }

    /// The model's points at `pose` drawn into a `w` x `h` edge map, and its distance map.
    fn drawn(
        model: &PpfModel,
        pose: &Pose,
        cam: &Camera,
        w: usize,
        h: usize,
    ) -> (Vec<bool>, Vec<f32>) {
        let mut edges = vec![false; w * h];
        for p in &model.points {
            let q = pose.transform_point(&Point3::new(p[0] as f64, p[1] as f64, p[2] as f64));
            let [u, v] = cam.project(&q);
            edges[v.round() as usize * w + u.round() as usize] = true;
        }
        let on: Vec<(f32, f32)> = (0..w * h)
            .filter(|&i| edges[i])
            .map(|i| ((i % w) as f32, (i / w) as f32))
            .collect();
        let distance = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f32, (i / w) as f32);
                on.iter()
                    .map(|&(a, b)| (a - x).hypot(b - y))
                    .fold(f32::INFINITY, f32::min)
            })
            .collect();
        (edges, distance)
    }

    #[test]
    fn a_pose_slid_in_the_image_plane_is_aligned_back() {
        let model = outline_model();
        let cam = Camera {
            fx: 800.0,
            fy: 800.0,
            cx: 160.0,
            cy: 120.0,
            dist: [0.0; 5],
        };
        let truth = Pose::new(Vector3::new(2.0, -1.0, 400.0), Vector3::new(0.0, 0.0, 0.3));
        let (edges, distance) = drawn(&model, &truth, &cam, 320, 240);
        let image = EdgeImage {
            width: 320,
            height: 240,
            edges: &edges,
            distance: &distance,
        };
        // 3 mm (6 px) across and 4 degrees about the line of sight.
        let slid = Pose::new(Vector3::new(3.0, 0.5, 0.0), Vector3::new(0.0, 0.0, 0.07)) * truth;
        let out = align_in_image(&model, &[slid, truth], &cam, &image, 0.2, 16).unwrap();
        for p in &out {
            let off = (p.translation.vector - truth.translation.vector).norm();
            let turn = p.rotation.angle_to(&truth.rotation).to_degrees();
            assert!(off < 0.3 && turn < 0.3, "{off} mm, {turn} deg");
        }
        // Beyond the reach nothing pulls; no steps, no move.
        let stay = align_in_image(&model, &[slid], &cam, &image, 0.001, 16).unwrap();
        assert_eq!(stay[0], slid);
        assert_eq!(
            align_in_image(&model, &[slid], &cam, &image, 0.2, 0).unwrap()[0],
            slid
        );
        assert!(align_in_image(&model, &[slid], &cam, &image, f32::NAN, 16).is_err());
        assert!(align_in_image(&model, &[slid], &cam, &image, 0.0, 16).is_err());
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

//! The PPF model: sampled model points with directions, grouped into appearance models
//! (views), and the hash table of their point pair features.

use crate::error::{invalid, Result};
use crate::features::{alpha, alpha_bin, pair_feature, FeatureKind, Quantizer};
use crate::geometry::{
    dist2, dot, frame_to_x_axis, is_finite, norm, normalize, sub, Pose, RigidF32, Vec3,
};
use crate::pointset::voxel_groups;
use rayon::prelude::*;
use std::collections::HashMap;
use std::f32::consts::TAU;

/// The most hash table entries (point pairs) a model may hold: about 7 GB.
pub const MAX_TABLE_ENTRIES: u64 = 250_000_000;

/// Parameters a model is built with; they are stored in the model file.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelParams {
    /// Surface normals (S2S) or boundary tangent lines (B2B-TL).
    pub kind: FeatureKind,
    /// Distance step as a fraction of the diameter: d_dist = tau_d * D (paper: 0.07).
    pub tau_d: f32,
    /// Angle step in radians (paper: 3.6 degrees); also the alpha bin width.
    pub d_angle: f32,
    /// Voxel size for sampling the model, as a fraction of D (0 = use the points as given).
    pub sampling_fraction: f32,
    /// Object diameter D in model units; `None` = computed from the points.
    pub diameter: Option<f32>,
}

impl Default for ModelParams {
    fn default() -> Self {
        ModelParams {
            kind: FeatureKind::Surface,
            tau_d: 0.07,
            d_angle: 3.6f32.to_radians(),
            sampling_fraction: 0.04,
            diameter: None,
        }
    }
}

/// Hash table in compressed rows: for key `keys[i]` the entries are
/// `entry_ref[starts[i]..starts[i+1]]` (model reference point) and the matching `entry_alpha`
/// and `entry_cos`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct HashTable {
    pub keys: Vec<u32>,
    pub starts: Vec<u32>,
    pub entry_ref: Vec<u32>,
    pub entry_alpha: Vec<f32>,
    /// cos(u_r, d) of the pair with the reference point's stored direction, times 127: its sign
    /// tells which sign of a tangent line the pair's geometry picks (see [`pair_orientation`]).
    pub entry_cos: Vec<i8>,
    index: HashMap<u32, u32, FastKeyHash>,
}

/// One model pair as the table stores it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Entry {
    pub model_ref: u32,
    pub alpha: f32,
    pub cos: i8,
}

/// cos(u_r, d) of a pair in the table's i8 form: the pair's own orientation of the reference
/// tangent line. A tangent line u_r has no sign, but the pair does: the sign that points
/// towards the partner (cos >= 0). A scene pair and the model pair it matches agree on it, so
/// each match needs to vote for one frame sign only, except where u_r is nearly perpendicular
/// to d and noise may turn the sign over.
#[inline]
pub fn pair_orientation(u_r: Vec3, p_r: Vec3, p_i: Vec3) -> i8 {
    let d = sub(p_i, p_r);
    let len = norm(d);
    let c = if len > 0.0 { dot(u_r, d) / len } else { 0.0 };
    (c.clamp(-1.0, 1.0) * 127.0).round() as i8
}

/// A multiplicative hasher for u32 keys (std's SipHash is needlessly slow here).
#[derive(Clone, Copy, Default, Debug)]
pub struct FastKeyHash;

#[derive(Default)]
pub struct FastKeyHasher(u64);

impl std::hash::Hasher for FastKeyHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0.rotate_left(8) ^ b as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        }
    }
    fn write_u32(&mut self, i: u32) {
        self.0 = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
}

impl std::hash::BuildHasher for FastKeyHash {
    type Hasher = FastKeyHasher;
    fn build_hasher(&self) -> FastKeyHasher {
        FastKeyHasher(0)
    }
}

impl HashTable {
    /// Assembles a table from its compressed rows, checking their consistency.
    pub fn from_parts(
        keys: Vec<u32>,
        starts: Vec<u32>,
        entry_ref: Vec<u32>,
        entry_alpha: Vec<f32>,
        entry_cos: Vec<i8>,
        n_points: usize,
    ) -> std::result::Result<Self, String> {
        if starts.len() != keys.len() + 1 || starts.first() != Some(&0) {
            return Err("hash table rows do not match its keys".into());
        }
        if *starts.last().unwrap_or(&0) as usize != entry_ref.len()
            || entry_ref.len() != entry_alpha.len()
            || entry_ref.len() != entry_cos.len()
        {
            return Err("hash table entries do not match its rows".into());
        }
        if starts.windows(2).any(|w| w[0] > w[1]) || keys.windows(2).any(|w| w[0] >= w[1]) {
            return Err("hash table rows are not ordered".into());
        }
        if entry_ref.iter().any(|&r| r as usize >= n_points) {
            return Err("hash table refers to a point that does not exist".into());
        }
        // Alphas are wrapped angles: voting relies on it (see `alpha_bin_position`).
        if entry_alpha
            .iter()
            .any(|a| !(a.is_finite() && a.abs() <= std::f32::consts::PI))
        {
            return Err("hash table holds an angle outside [-pi, pi]".into());
        }
        let index = keys
            .iter()
            .enumerate()
            .map(|(i, &k)| (k, i as u32))
            .collect();
        Ok(HashTable {
            keys,
            starts,
            entry_ref,
            entry_alpha,
            entry_cos,
            index,
        })
    }

    /// Entries (reference point, alpha_m, cos) stored under `key`.
    #[inline]
    pub fn lookup(&self, key: u32) -> (&[u32], &[f32], &[i8]) {
        match self.index.get(&key) {
            Some(&i) => {
                let (a, b) = (
                    self.starts[i as usize] as usize,
                    self.starts[i as usize + 1] as usize,
                );
                (
                    &self.entry_ref[a..b],
                    &self.entry_alpha[a..b],
                    &self.entry_cos[a..b],
                )
            }
            None => (&[], &[], &[]),
        }
    }

    pub fn len(&self) -> usize {
        self.entry_ref.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entry_ref.is_empty()
    }
}

/// A built model. Poses found with it map model coordinates to scene coordinates.
#[derive(Clone, Debug)]
pub struct PpfModel {
    pub params: ModelParams,
    /// Diameter D actually used (model units).
    pub diameter: f32,
    /// Length unit of the model's coordinates, e.g. "mm".
    pub units: String,
    /// The model's points: one per voxel of the sampling grid, however many views show it.
    pub points: Vec<Vec3>,
    /// Unit normal (Surface) or tangent (Boundary) per point.
    pub directions: Vec<Vec3>,
    /// Points each appearance model (view) shows, ascending ids. Pairs are formed only between
    /// points that share a view; a pair several views show is stored once.
    pub views: Vec<Vec<u32>>,
    /// Unit direction from `centre` towards each view's camera (model frame); zero for a model
    /// of one unnamed view.
    pub view_directions: Vec<Vec3>,
    /// Centre of the points' bounding box, where the views look at (derived, not stored).
    pub centre: Vec3,
    pub quantizer: Quantizer,
    pub alpha_bins: usize,
    pub table: HashTable,
    /// Local frame T_g_m of each point (derived, not stored).
    pub frames: Vec<RigidF32>,
}

/// Which appearance model (view) each input point belongs to, and where each view looks from.
#[derive(Clone, Copy, Debug)]
pub struct ViewSpec<'a> {
    /// View id of each point.
    pub point_view: &'a [u32],
    /// Direction (model frame) from the part towards each view's camera, indexed by view id.
    pub directions: &'a [Vec3],
}

/// Diameter of a point set: the largest distance between two of its points, exactly the
/// value comparing every pair gives. A few farthest-point sweeps give a lower bound; a point
/// whose farthest possible partner (the far corner of the points' bounding box, or the far
/// side of their bounding sphere) lies no farther than that bound is in no longer pair, so
/// only the pairs among the rest are compared. A part's CAD vertices leave a few hundred of
/// hundreds of thousands (every pair of 300,000 took about 30 s); points on a sphere leave all.
pub fn diameter_of(points: &[Vec3]) -> f32 {
    if points.len() < 2 {
        return 0.0;
    }
    // The farthest point from `from`: on a tie the lower index, whatever the thread count.
    let farthest = |from: Vec3| {
        points
            .par_iter()
            .enumerate()
            .map(|(i, &q)| (dist2(from, q), i))
            .reduce(
                || (0.0, usize::MAX),
                |a, b| {
                    if b.0 > a.0 || (b.0 == a.0 && b.1 < a.1) {
                        b
                    } else {
                        a
                    }
                },
            )
    };
    let (mut best, mut from) = (0.0f32, 0);
    for _ in 0..4 {
        let (d2, far) = farthest(points[from]);
        if d2 <= best {
            break;
        }
        (best, from) = (d2, far);
    }
    let lower = (best as f64).sqrt();
    let (lo, hi) = points.iter().fold(
        ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]),
        |(mut lo, mut hi), p| {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a] as f64);
                hi[a] = hi[a].max(p[a] as f64);
            }
            (lo, hi)
        },
    );
    let centre: [f64; 3] = std::array::from_fn(|a| 0.5 * (lo[a] + hi[a]));
    let from_centre = |p: &Vec3| -> f64 {
        (0..3)
            .map(|a| (p[a] as f64 - centre[a]).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let radius = points.iter().map(from_centre).fold(0.0, f64::max);
    // The bounds are computed in f64, the pairs' distances in f32: the margin keeps every
    // pair whose rounded distance could still beat the bound's.
    let margin = 1.0 + 1e-5;
    let candidates: Vec<Vec3> = points
        .iter()
        .filter(|p| {
            let corner = (0..3)
                .map(|a| {
                    let v = p[a] as f64;
                    (v - lo[a]).max(hi[a] - v).powi(2)
                })
                .sum::<f64>()
                .sqrt();
            corner.min(from_centre(p) + radius) * margin > lower
        })
        .copied()
        .collect();
    candidates
        .par_iter()
        .enumerate()
        .map(|(i, &p)| {
            candidates[i + 1..]
                .iter()
                .map(|&q| dist2(p, q))
                .fold(0.0f32, f32::max)
        })
        .reduce(|| best, f32::max)
        .sqrt()
}

/// The sign of a tangent line chosen from the line alone: its largest component positive.
/// Local frames of the line then do not depend on the sign the caller happened to pass, so a
/// pair and its tangent-flipped twin vote into exactly the same cells.
pub fn canonical_line_direction(u: Vec3) -> Vec3 {
    let big = (0..3)
        .max_by(|&a, &b| u[a].abs().total_cmp(&u[b].abs()))
        .unwrap_or(0);
    if u[big] < 0.0 {
        [-u[0], -u[1], -u[2]]
    } else {
        u
    }
}

/// Validates points with unit directions and returns the directions normalised (and, for
/// tangent lines, with their canonical sign).
pub(crate) fn check_oriented_points(
    points: &[Vec3],
    directions: &[Vec3],
    pname: &'static str,
    dname: &'static str,
    kind: FeatureKind,
) -> Result<Vec<Vec3>> {
    if points.is_empty() {
        return Err(invalid(pname, "needs at least one point, got none"));
    }
    if directions.len() != points.len() {
        return Err(invalid(
            dname,
            format!(
                "needs one direction per point: {} points, {} directions",
                points.len(),
                directions.len()
            ),
        ));
    }
    if let Some(i) = points.iter().position(|p| !is_finite(*p)) {
        return Err(invalid(
            pname,
            format!("point {i} is not finite (NaN or inf); drop invalid points first"),
        ));
    }
    directions
        .iter()
        .enumerate()
        .map(|(i, &u)| {
            let u = normalize(u).ok_or_else(|| {
                invalid(
                    dname,
                    format!("direction {i} has zero length or is not finite"),
                )
            })?;
            Ok(if kind == FeatureKind::Boundary {
                canonical_line_direction(u)
            } else {
                u
            })
        })
        .collect()
}

impl ModelParams {
    pub(crate) fn validate(&self) -> Result<()> {
        if !(self.tau_d.is_finite() && self.tau_d > 0.0 && self.tau_d <= 1.0) {
            return Err(invalid(
                "tau_d",
                format!("must be in (0, 1], got {}", self.tau_d),
            ));
        }
        let deg = self.d_angle.to_degrees();
        if !(deg.is_finite() && (0.5..=45.0).contains(&deg)) {
            return Err(invalid(
                "d_angle",
                format!("must be between 0.5 and 45 degrees, got {deg}"),
            ));
        }
        if !(self.sampling_fraction.is_finite() && (0.0..=1.0).contains(&self.sampling_fraction)) {
            return Err(invalid(
                "sampling_fraction",
                format!("must be in [0, 1], got {}", self.sampling_fraction),
            ));
        }
        if let Some(d) = self.diameter {
            if !(d.is_finite() && d > 0.0) {
                return Err(invalid(
                    "diameter",
                    format!("must be a positive length, got {d}"),
                ));
            }
        }
        Ok(())
    }
}

impl PpfModel {
    /// Builds a model from points with directions. `point_view` names the appearance model of
    /// each point (`None` = a single view). Each view is voxel-sampled at
    /// `sampling_fraction * D`; pairs within D are hashed in parallel, only inside one view.
    /// Entries with the same key, reference point and alpha bin would cast identical votes and
    /// are stored once.
    pub fn build(
        points: &[Vec3],
        directions: &[Vec3],
        views: Option<ViewSpec>,
        params: ModelParams,
        units: &str,
    ) -> Result<Self> {
        params.validate()?;
        let dirs = check_oriented_points(points, directions, "points", "directions", params.kind)?;
        if let Some(v) = views {
            if v.point_view.len() != points.len() {
                return Err(invalid(
                    "views",
                    format!(
                        "needs one view id per point: {} points, {} ids",
                        points.len(),
                        v.point_view.len()
                    ),
                ));
            }
            if let Some(&id) = v
                .point_view
                .iter()
                .find(|&&id| id as usize >= v.directions.len())
            {
                return Err(invalid(
                    "views",
                    format!(
                        "view id {id} has no direction ({} view directions given)",
                        v.directions.len()
                    ),
                ));
            }
            if v.directions.iter().any(|&u| normalize(u).is_none()) {
                return Err(invalid(
                    "view_directions",
                    "every view direction must be finite and non-zero",
                ));
            }
        }
        if units.trim().is_empty() {
            return Err(invalid(
                "units",
                "must name a length unit such as \"mm\" or \"m\"",
            ));
        }
        let diameter = match params.diameter {
            Some(d) => d,
            None => diameter_of(points),
        };
        if diameter.is_nan() || diameter <= 0.0 {
            return Err(invalid(
                "points",
                "all points coincide: the object has no extent",
            ));
        }
        // One model point per voxel of all views' points together: the views' copies of one
        // place on the part become one point (its accumulator row and its pairs are shared).
        let (keep, point_of): (Vec<usize>, Vec<u32>) = if params.sampling_fraction > 0.0 {
            voxel_groups(points, params.sampling_fraction * diameter)?
        } else {
            (
                (0..points.len()).collect(),
                (0..points.len() as u32).collect(),
            )
        };
        let sel_points: Vec<Vec3> = keep.iter().map(|&i| points[i]).collect();
        let sel_dirs: Vec<Vec3> = keep.iter().map(|&i| dirs[i]).collect();
        let (members, view_directions) = match views {
            None => (vec![(0..sel_points.len() as u32).collect()], vec![[0.0; 3]]),
            Some(v) => {
                // Views without points are dropped; the rest keep their order.
                let mut ids = v.point_view.to_vec();
                ids.sort_unstable();
                ids.dedup();
                let mut members = vec![Vec::new(); ids.len()];
                for (i, &id) in v.point_view.iter().enumerate() {
                    let slot = ids.binary_search(&id).expect("id listed");
                    members[slot].push(point_of[i]);
                }
                for m in &mut members {
                    m.sort_unstable();
                    m.dedup();
                }
                let dirs = ids
                    .iter()
                    .map(|&id| normalize(v.directions[id as usize]).expect("checked"))
                    .collect();
                (members, dirs)
            }
        };
        // Every ordered pair of a view's points is an entry (about 30 bytes): refused before the
        // allocation that would end the process (20,000 points given as they are took > 8 GB).
        let pairs: u64 = members
            .iter()
            .map(|m| (m.len() as u64) * (m.len() as u64).saturating_sub(1))
            .sum();
        if pairs > MAX_TABLE_ENTRIES {
            return Err(invalid(
                "points",
                format!(
                    "{} model points (after sampling_fraction {}) make {pairs} point pairs, more than the {MAX_TABLE_ENTRIES} a model holds: sample them (e.g. sampling_fraction 0.04) or give fewer points",
                    sel_points.len(),
                    params.sampling_fraction
                ),
            ));
        }
        let (quantizer, alpha_bins, frames, centre) =
            derived_parts(&params, diameter, &sel_points, &sel_dirs);
        let table = build_table(
            &sel_points,
            &sel_dirs,
            &members,
            &frames,
            params.kind,
            &quantizer,
            alpha_bins,
            diameter,
        );
        Ok(PpfModel {
            params,
            diameter,
            units: units.to_string(),
            points: sel_points,
            directions: sel_dirs,
            views: members,
            view_directions,
            centre,
            quantizer,
            alpha_bins,
            table,
            frames,
        })
    }

    /// Re-creates a model from stored parts (used by the model file reader).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn from_parts(
        params: ModelParams,
        diameter: f32,
        units: String,
        points: Vec<Vec3>,
        directions: Vec<Vec3>,
        views: Vec<Vec<u32>>,
        view_directions: Vec<Vec3>,
        table: HashTable,
    ) -> Self {
        let (quantizer, alpha_bins, frames, centre) =
            derived_parts(&params, diameter, &points, &directions);
        PpfModel {
            params,
            diameter,
            units,
            points,
            directions,
            views,
            view_directions,
            centre,
            quantizer,
            alpha_bins,
            table,
            frames,
        }
    }

    pub fn n_views(&self) -> u32 {
        self.views.len() as u32
    }

    /// Indices of the points of view `v`.
    pub fn view_points(&self, v: u32) -> Vec<usize> {
        self.views[v as usize].iter().map(|&i| i as usize).collect()
    }

    /// The view whose camera direction is nearest to that of a viewer at the origin of the
    /// frame `pose` maps the model into (the sensor, for a model -> sensor pose).
    pub fn seen_view(&self, pose: &Pose) -> u32 {
        if self.views.len() == 1 {
            return 0;
        }
        let eye = pose.inverse_transform_point(&nalgebra::Point3::origin());
        let look = [
            eye.x as f32 - self.centre[0],
            eye.y as f32 - self.centre[1],
            eye.z as f32 - self.centre[2],
        ];
        let mut best = (f32::NEG_INFINITY, 0);
        for (v, &u) in self.view_directions.iter().enumerate() {
            let c = dot(u, look);
            if c > best.0 {
                best = (c, v as u32);
            }
        }
        best.1
    }
}

/// What a model derives from its parameters and points instead of storing: the quantizer,
/// the alpha bin count, each point's local frame and the points' bounding-box centre.
fn derived_parts(
    params: &ModelParams,
    diameter: f32,
    points: &[Vec3],
    dirs: &[Vec3],
) -> (Quantizer, usize, Vec<RigidF32>, Vec3) {
    let quantizer = Quantizer::new(
        params.kind,
        params.tau_d * diameter,
        params.d_angle,
        diameter,
    );
    let alpha_bins = ((TAU / params.d_angle).round() as usize).max(4);
    let frames = points
        .iter()
        .zip(dirs)
        .map(|(&p, &u)| RigidF32::from_pose(&frame_to_x_axis(p, u)))
        .collect();
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    for p in points {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let centre = [
        (lo[0] + hi[0]) / 2.0,
        (lo[1] + hi[1]) / 2.0,
        (lo[2] + hi[2]) / 2.0,
    ];
    (quantizer, alpha_bins, frames, centre)
}

#[allow(clippy::too_many_arguments)]
fn build_table(
    points: &[Vec3],
    dirs: &[Vec3],
    views: &[Vec<u32>],
    frames: &[RigidF32],
    kind: FeatureKind,
    q: &Quantizer,
    alpha_bins: usize,
    diameter: f32,
) -> HashTable {
    let mut views_of: Vec<Vec<u32>> = vec![Vec::new(); points.len()];
    for (v, members) in views.iter().enumerate() {
        for &i in members {
            views_of[i as usize].push(v as u32);
        }
    }
    let d2 = diameter * diameter;
    // (key, reference point, alpha bin, alpha, cos) per pair; one Vec per reference point, in order.
    let mut rows: Vec<(u32, u32, u32, f32, i8)> = (0..points.len())
        .into_par_iter()
        .flat_map_iter(|i| {
            let (p_r, u_r) = (points[i], dirs[i]);
            let frame = &frames[i];
            // Every point that shares a view with i, once.
            let partners: Vec<u32> = match views_of[i].as_slice() {
                [v] => views[*v as usize].clone(),
                several => {
                    let mut all: Vec<u32> = several
                        .iter()
                        .flat_map(|&v| views[v as usize].iter().copied())
                        .collect();
                    all.sort_unstable();
                    all.dedup();
                    all
                }
            };
            partners
                .into_iter()
                .filter(move |&j| j as usize != i)
                .filter_map(move |j| {
                    let (p_i, u_i) = (points[j as usize], dirs[j as usize]);
                    if dist2(p_r, p_i) > d2 {
                        return None;
                    }
                    let f = pair_feature(kind, p_r, u_r, p_i, u_i)?;
                    let key = q.key(&f)?;
                    let a = alpha(frame, p_i);
                    let c = pair_orientation(u_r, p_r, p_i);
                    Some((key, i as u32, alpha_bin(a, alpha_bins) as u32, a, c))
                })
                .collect::<Vec<_>>()
        })
        .collect();
    // Sorting with the full tuple makes the table independent of thread scheduling.
    rows.par_sort_unstable_by(|a, b| {
        (a.0, a.1, a.2, a.4 < 0)
            .cmp(&(b.0, b.1, b.2, b.4 < 0))
            .then(a.3.total_cmp(&b.3))
            .then(a.4.cmp(&b.4))
    });
    rows.dedup_by(|b, a| a.0 == b.0 && a.1 == b.1 && a.2 == b.2 && (a.4 < 0) == (b.4 < 0));
    let mut keys = Vec::new();
    let mut starts = Vec::new();
    let mut entry_ref = Vec::with_capacity(rows.len());
    let mut entry_alpha = Vec::with_capacity(rows.len());
    let mut entry_cos = Vec::with_capacity(rows.len());
    for (n, &(k, r, _, a, c)) in rows.iter().enumerate() {
        if keys.last() != Some(&k) {
            keys.push(k);
            starts.push(n as u32);
        }
        entry_ref.push(r);
        entry_alpha.push(a);
        entry_cos.push(c);
    }
    starts.push(rows.len() as u32);
    HashTable::from_parts(
        keys,
        starts,
        entry_ref,
        entry_alpha,
        entry_cos,
        points.len(),
    )
    .expect("table built consistently")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every pair compared: what `diameter_of` must equal, bit for bit.
    fn diameter_of_every_pair(points: &[Vec3]) -> f32 {
        let mut best = 0.0f32;
        for (i, &p) in points.iter().enumerate() {
            for &q in &points[i + 1..] {
                best = best.max(dist2(p, q));
            }
        }
        best.sqrt()
    }

    /// A small deterministic generator (the crate has no random-number dependency).
    fn unit_numbers(seed: u64) -> impl FnMut() -> f32 {
        let mut s = seed;
        move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 24) as f32
        }
    }

    #[test]
    fn the_diameter_is_that_of_every_pair_compared() {
        let mut next = unit_numbers(7);
        let mut sets: Vec<Vec<Vec3>> = Vec::new();
        // A box's surface and inside, a sphere's surface (nothing pruned), a flat plate, a
        // line, coincident points, two points, one far outlier, ties (a cube's corners).
        sets.push(
            (0..3000)
                .map(|_| [80.0 * next(), 30.0 * next(), 12.0 * next()])
                .collect(),
        );
        sets.push(
            (0..2000)
                .map(|_| {
                    let (z, a) = (2.0 * next() - 1.0, std::f32::consts::TAU * next());
                    let r = (1.0 - z * z).sqrt();
                    [50.0 * r * a.cos(), 50.0 * r * a.sin(), 50.0 * z]
                })
                .collect(),
        );
        sets.push(
            (0..2000)
                .map(|_| [100.0 * next(), 40.0 * next(), 0.0])
                .collect(),
        );
        sets.push((0..500).map(|i| [i as f32 * 0.1, 0.0, 0.0]).collect());
        sets.push(vec![[1.0, 2.0, 3.0]; 50]);
        sets.push(vec![[0.0, 0.0, 0.0], [3.0, 4.0, 0.0]]);
        let mut outlier: Vec<Vec3> = (0..1000).map(|_| [next(), next(), next()]).collect();
        outlier.push([-500.0, 20.0, 7.0]);
        sets.push(outlier);
        sets.push(
            (0..8)
                .map(|c| [(c & 1) as f32, ((c >> 1) & 1) as f32, ((c >> 2) & 1) as f32])
                .collect(),
        );
        for (k, pts) in sets.iter().enumerate() {
            assert_eq!(
                diameter_of(pts).to_bits(),
                diameter_of_every_pair(pts).to_bits(),
                "set {k}"
            );
        }
        assert_eq!(diameter_of(&[[1.0, 2.0, 3.0]]), 0.0);
        assert_eq!(diameter_of(&[]), 0.0);
    }

    #[test]
    fn the_diameter_is_the_same_whatever_the_thread_count() {
        let mut next = unit_numbers(11);
        let pts: Vec<Vec3> = (0..20_000)
            .map(|_| [60.0 * next(), 60.0 * next(), 60.0 * next()])
            .collect();
        let with = |n| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(n)
                .build()
                .unwrap()
                .install(|| diameter_of(&pts))
        };
        assert_eq!(with(1).to_bits(), with(3).to_bits());
    }
}

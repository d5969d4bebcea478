//! Voting: scene reference points pair with their neighbours within D, each pair's key looks up
//! model pairs, and every match votes for (model reference point, frame sign, alpha bin).

use crate::features::{
    alpha, alpha_bin, alpha_bin_centre, alpha_bin_position, pair_feature, wrap_bin,
};
use crate::geometry::{frame_to_x_axis, Pose, RigidF32, Vec3};
use crate::model::{pair_orientation, PpfModel};
use crate::spatial::PointTree;
use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use rayon::prelude::*;
use std::collections::HashMap;

/// Voting options (the sampling fractions are the paper's P_ref and P_referred).
#[derive(Clone, Debug, PartialEq)]
pub struct VotingParams {
    /// Fraction of scene points used as reference points (P_ref).
    pub ref_fraction: f32,
    /// Fraction of the points within D of a reference point it is paired with (P_referred).
    pub referred_fraction: f32,
    /// Also look up the neighbouring key on the near side of each bin border (Vidal et al.).
    pub spread_keys: bool,
    /// Also vote for the alpha bin next to the one hit, on the side nearer the angle.
    pub spread_alpha: bool,
    /// One vote per (key, scene alpha bin) per reference point (Hinterstoisser et al.).
    pub suppress_duplicate_votes: bool,
    /// Besides its best cell, a reference point reports cells with at least this fraction of
    /// the best cell's votes ...
    pub peak_fraction: f32,
    /// ... up to this many candidates per reference point.
    pub max_peaks_per_reference: usize,
    /// Tangent lines (boundary models): a pair orients its reference line towards its partner,
    /// and a match votes only for the frame sign on which the scene and model pair agree,
    /// unless either pair's line is within this angle (degrees) of perpendicular to the pair,
    /// where noise may turn the orientation over; then it votes for both signs. 90 = always
    /// both (the sign-blind rule).
    pub sign_tolerance_deg: f32,
    /// Reads at most this many of a key's table entries, evenly spread over them (0 = all).
    /// A surface model of flat faces holds thousands of coplanar pairs under one key; they
    /// vote for every place on a face and are most of the voting time.
    pub max_entries_per_key: usize,
}

impl VotingParams {
    /// [`VotingParams::sign_tolerance_deg`] in the i8 cosine units of the table.
    fn sign_limit(&self) -> i16 {
        if self.sign_tolerance_deg >= 90.0 {
            // Every pair, even one along its tangent line (|cos| rounds to 127).
            return i16::MAX;
        }
        (127.0 * self.sign_tolerance_deg.max(0.0).to_radians().sin()).round() as i16
    }
}

impl Default for VotingParams {
    fn default() -> Self {
        VotingParams {
            ref_fraction: 0.2,
            referred_fraction: 1.0,
            spread_keys: false,
            spread_alpha: true,
            suppress_duplicate_votes: true,
            peak_fraction: 0.9,
            max_peaks_per_reference: 3,
            sign_tolerance_deg: 5.0,
            max_entries_per_key: 0,
        }
    }
}

/// A pose hypothesis from one voting peak.
#[derive(Clone, Debug)]
pub struct Candidate {
    /// Model -> scene.
    pub pose: Pose,
    pub votes: u32,
    pub model_ref: u32,
    pub view: u32,
}

/// Indices `i` of `0..n` selected by an even, deterministic stride of `fraction`.
pub fn fraction_indices(n: usize, fraction: f32) -> impl Iterator<Item = usize> {
    let f = fraction.clamp(0.0, 1.0) as f64;
    (0..n).filter(move |&i| ((i + 1) as f64 * f).floor() > (i as f64 * f).floor())
}

/// The flipped frame of a tangent line: R_y(pi) * T, so that alpha in it is minus alpha in T.
fn flipped(frame: &Pose) -> Pose {
    Isometry3::from_parts(
        Default::default(),
        UnitQuaternion::from_axis_angle(&Vector3::y_axis(), std::f64::consts::PI),
    ) * frame
}

struct VoteState {
    /// Votes per (model point, frame sign, alpha bin) cell: u16 halves the memory the
    /// scattered increments touch (the accumulator of a MEAM model spans megabytes).
    acc: Vec<u16>,
    /// The cells voted for, each once, in the first `n_touched` places (the rest is room
    /// for the next bucket's votes: written always, kept only when new, without a branch).
    touched: Vec<u32>,
    n_touched: usize,
    keys: Vec<u32>,
    seen: HashMap<u32, u128, crate::model::FastKeyHash>,
}

/// What every reference point's vote reads.
struct Voting<'a> {
    model: &'a PpfModel,
    scene: &'a [Vec3],
    scene_dirs: &'a [Vec3],
    tree: &'a PointTree,
    params: &'a VotingParams,
    sign_limit: i16,
}

/// Votes over the scene and returns the candidates of every reference point, in reference order.
/// `scene` holds points with unit directions of the same kind as the model.
pub fn vote(
    model: &PpfModel,
    scene: &[Vec3],
    scene_dirs: &[Vec3],
    tree: &PointTree,
    params: &VotingParams,
) -> Vec<Candidate> {
    let n_signs = model.params.kind.signs();
    let n_alpha = model.alpha_bins;
    let cells = model.points.len() * n_signs * n_alpha;
    let refs: Vec<usize> = fraction_indices(scene.len(), params.ref_fraction).collect();
    let v = Voting {
        model,
        scene,
        scene_dirs,
        tree,
        params,
        sign_limit: params.sign_limit(),
    };
    refs.par_iter()
        .map_init(
            || VoteState {
                acc: vec![0; cells],
                touched: Vec::new(),
                n_touched: 0,
                keys: Vec::new(),
                seen: HashMap::default(),
            },
            |st, &r| {
                let frame_s = frame_to_x_axis(scene[r], scene_dirs[r]);
                v.cast(st, r, &frame_s);
                let peaks = take_peaks(st, params);
                peaks
                    .into_iter()
                    .map(|(cell, votes)| {
                        let cell = cell as usize;
                        let b = cell % n_alpha;
                        let sign = (cell / n_alpha) % n_signs;
                        let mr = cell / (n_alpha * n_signs);
                        let mut frame_m = frame_to_x_axis(model.points[mr], model.directions[mr]);
                        if sign == 1 {
                            frame_m = flipped(&frame_m);
                        }
                        let a = alpha_bin_centre(b, n_alpha) as f64;
                        let rx = Isometry3::rotation(Vector3::x() * a);
                        let pose = frame_s.inverse() * rx * frame_m;
                        Candidate {
                            view: model.seen_view(&pose),
                            pose,
                            votes,
                            model_ref: mr as u32,
                        }
                    })
                    .collect::<Vec<_>>()
            },
        )
        .flatten()
        .collect()
}

impl Voting<'_> {
    /// Every vote of reference point `r` (local frame `frame_s`) into `st`.
    fn cast(&self, st: &mut VoteState, r: usize, frame_s: &Pose) {
        let (model, scene, scene_dirs, params) =
            (self.model, self.scene, self.scene_dirs, self.params);
        let n_signs = model.params.kind.signs();
        let n_alpha = model.alpha_bins;
        let sign_limit = self.sign_limit;
        let (p_r, u_r) = (scene[r], scene_dirs[r]);
        let frame_s32 = RigidF32::from_pose(frame_s);
        let neigh = self.tree.within(p_r, model.diameter);
        let VoteState {
            acc,
            touched,
            n_touched,
            keys,
            seen,
        } = st;
        seen.clear();
        let m = neigh.len();
        for k in fraction_indices(m, params.referred_fraction) {
            let j = neigh[k];
            if j == r {
                continue;
            }
            let Some(f) = pair_feature(model.params.kind, p_r, u_r, scene[j], scene_dirs[j]) else {
                continue;
            };
            if params.spread_keys {
                model.quantizer.spread_keys(&f, keys);
            } else {
                keys.clear();
                keys.extend(model.quantizer.key(&f));
            }
            let a_s = alpha(&frame_s32, scene[j]);
            let a_s_bin = alpha_bin(a_s, n_alpha);
            let c_s = pair_orientation(u_r, p_r, scene[j]);
            let scene_unsure = (c_s as i16).abs() < sign_limit;
            for &key in keys.iter() {
                if params.suppress_duplicate_votes {
                    let mask = seen.entry(key).or_insert(0);
                    let bit = 1u128 << a_s_bin;
                    if *mask & bit != 0 {
                        continue;
                    }
                    *mask |= bit;
                }
                let (refs_m, alphas_m, cos_m) = model.table.lookup(key);
                let stride = match params.max_entries_per_key {
                    0 => 1,
                    cap => refs_m.len().div_ceil(cap).max(1),
                };
                // An entry votes for at most 2 signs x 2 bins.
                let room = *n_touched + 4 * refs_m.len().div_ceil(stride);
                if touched.len() < room {
                    touched.resize(room, 0);
                }
                let mut tally = Tally {
                    acc,
                    touched,
                    n_touched: *n_touched,
                    n_alpha,
                    spread_alpha: params.spread_alpha,
                };
                for ((&mr, &am), &cm) in refs_m.iter().zip(alphas_m).zip(cos_m).step_by(stride) {
                    let row = mr as usize * n_signs;
                    // am and a_s lie in [-pi, pi): the difference needs no wrap, the bin
                    // index wraps. Sign 0: the model's stored direction goes with the scene's.
                    if n_signs == 1 {
                        tally.vote(row * n_alpha, am - a_s);
                    } else if scene_unsure || (cm as i16).abs() < sign_limit {
                        tally.vote(row * n_alpha, am - a_s);
                        tally.vote((row + 1) * n_alpha, -am - a_s);
                    } else {
                        // The one sign on which the pairs agree.
                        let flip = (cm < 0) != (c_s < 0);
                        let a = if flip { -am } else { am } - a_s;
                        tally.vote((row + flip as usize) * n_alpha, a);
                    }
                }
                *n_touched = tally.n_touched;
            }
        }
    }
}

/// The accumulator's parts one bucket's votes write, held apart from it so that the count
/// of cells listed stays in a register (stores into the counts could otherwise be stores into
/// it, as far as the compiler knows).
struct Tally<'a> {
    acc: &'a mut [u16],
    touched: &'a mut [u32],
    n_touched: usize,
    n_alpha: usize,
    spread_alpha: bool,
}

impl Tally<'_> {
    /// The votes of alpha difference `a` into the row of alpha bins from cell `base`: its bin,
    /// and the neighbouring bin when the angle is in the outer half of its bin, on the side it
    /// is nearer to. Without branches on the angle (a coin flip each).
    #[inline]
    fn vote(&mut self, base: usize, a: f32) {
        let n = self.n_alpha;
        let (b, frac) = alpha_bin_position(a, n);
        self.add(base + b, true);
        // b - 1 or b + 1, wrapped: in [n - 1, 2 n] before the wrap.
        let nb = wrap_bin(b + n - 1 + 2 * (frac >= 0.5) as usize, n);
        self.add(base + nb, self.spread_alpha && (frac - 0.5).abs() > 0.25);
    }

    /// One vote for `cell` when `counts` (none otherwise), without a branch on either.
    #[inline]
    fn add(&mut self, cell: usize, counts: bool) {
        let old = self.acc[cell];
        self.touched[self.n_touched] = cell as u32;
        self.n_touched += (counts & (old == 0)) as usize;
        self.acc[cell] = old.saturating_add(counts as u16);
    }
}

/// Best cells of the accumulator, then resets exactly the touched cells.
fn take_peaks(st: &mut VoteState, params: &VotingParams) -> Vec<(u32, u32)> {
    let touched = &st.touched[..st.n_touched];
    let best = touched
        .iter()
        .map(|&c| st.acc[c as usize] as u32)
        .max()
        .unwrap_or(0);
    let mut out = Vec::new();
    if best > 0 {
        let floor = ((params.peak_fraction.clamp(0.0, 1.0) * best as f32).ceil() as u32).max(1);
        out = touched
            .iter()
            .filter(|&&c| st.acc[c as usize] as u32 >= floor)
            .map(|&c| (c, st.acc[c as usize] as u32))
            .collect();
        out.sort_unstable_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
        out.truncate(params.max_peaks_per_reference.max(1));
    }
    for &c in touched {
        st.acc[c as usize] = 0;
    }
    st.n_touched = 0;
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(cells: usize, room: usize) -> VoteState {
        VoteState {
            acc: vec![0; cells],
            touched: vec![0; room],
            n_touched: 0,
            keys: Vec::new(),
            seen: HashMap::default(),
        }
    }

    /// One vote through a [`Tally`] of `st`, as a bucket's votes are cast.
    fn add_vote(st: &mut VoteState, cell: usize, counts: bool) {
        let mut t = Tally {
            acc: &mut st.acc,
            touched: &mut st.touched,
            n_touched: st.n_touched,
            n_alpha: 1,
            spread_alpha: false,
        };
        t.add(cell, counts);
        st.n_touched = t.n_touched;
    }

    /// The branch-free neighbouring bin is the one on the nearer side, wrapped, and counts
    /// only in the outer half of the bin.
    #[test]
    fn an_angle_votes_for_its_bin_and_the_nearer_neighbour() {
        let n = 50;
        for i in 0..4000 {
            let a = (-0.999 + 1.998 * i as f32 / 4000.0) * std::f32::consts::TAU;
            let (b, frac) = alpha_bin_position(a, n);
            let nb = if frac < 0.5 {
                if b == 0 {
                    n - 1
                } else {
                    b - 1
                }
            } else if b + 1 == n {
                0
            } else {
                b + 1
            };
            let mut st = state(2 * n, 2);
            let mut t = Tally {
                acc: &mut st.acc,
                touched: &mut st.touched,
                n_touched: 0,
                n_alpha: n,
                spread_alpha: true,
            };
            t.vote(n, a);
            let spread = (frac - 0.5).abs() > 0.25;
            assert_eq!(t.n_touched, 1 + spread as usize, "{a}");
            assert_eq!(
                &t.touched[..t.n_touched],
                &[(n + b) as u32, (n + nb) as u32][..t.n_touched],
                "{a}"
            );
        }
    }

    #[test]
    fn alpha_bins_of_unwrapped_differences_match_the_wrapped_ones() {
        use crate::geometry::wrap_angle;
        use std::f32::consts::TAU;
        for i in 0..2000 {
            let a = -0.999 * TAU + 1.998 * TAU * i as f32 / 2000.0;
            let (b, frac) = alpha_bin_position(a, 50);
            assert_eq!(b, alpha_bin(wrap_angle(a), 50), "{a}");
            assert!((0.0..1.0).contains(&frac));
        }
    }

    /// A vote that does not count leaves no trace; a cell voted for twice is reported once,
    /// with both votes; the peaks leave the accumulator clean for the next reference point.
    #[test]
    fn votes_count_where_they_should_and_peaks_reset_the_accumulator() {
        let mut st = state(16, 8);
        add_vote(&mut st, 3, true);
        add_vote(&mut st, 5, false);
        add_vote(&mut st, 3, true);
        add_vote(&mut st, 7, true);
        add_vote(&mut st, 7, false);
        assert_eq!(&st.touched[..st.n_touched], &[3, 7]);
        assert_eq!((st.acc[3], st.acc[5], st.acc[7]), (2, 0, 1));
        let params = VotingParams {
            peak_fraction: 0.0,
            ..Default::default()
        };
        assert_eq!(take_peaks(&mut st, &params), vec![(3, 2), (7, 1)]);
        assert!(st.acc.iter().all(|&v| v == 0) && st.n_touched == 0);
    }

    #[test]
    fn fraction_indices_take_the_requested_share() {
        assert_eq!(fraction_indices(10, 1.0).count(), 10);
        assert_eq!(
            fraction_indices(10, 0.5).collect::<Vec<_>>(),
            vec![1, 3, 5, 7, 9]
        );
        assert_eq!(fraction_indices(100, 0.2).count(), 20);
        assert_eq!(fraction_indices(10, 0.0).count(), 0);
    }
}

//! The matching pipeline: sample the scene, vote, verify, cluster, select instances, refine.

use crate::cluster::{greedy_clusters, mean_pose, ClusterRule};
use crate::error::{invalid, Result};
use crate::features::FeatureKind;
use crate::geometry::{Pose, Vec3};
use crate::icp::{icp, IcpMethod, IcpParams};
use crate::model::PpfModel;
use crate::pointset::voxel_downsample;
use crate::scene::SceneCloud;
use crate::verify::{even_subset, score, VerifyRule};
use crate::voting::{vote, VotingParams};
use rayon::prelude::*;
use std::time::Instant;

/// Greedy multi-instance selection: of the hypotheses whose scores are `initial`, take the
/// best (of equal scores, the first), let it explain its part of `state` (`explain`), rescore
/// the rest against it (`rescore`) and go on, up to `max_results`, while the best scores at
/// least `floor(the first taken's score)` (None before the first). Returns the indices taken,
/// in order, with their scores when taken.
///
/// `rescore` must never give a hypothesis more than it scored before (more explained never
/// raises a score: a scene point explained no longer counts, and the nearest one does not
/// change), so a score from an earlier round bounds the score now: only the hypothesis with
/// the highest bound is rescored, until the highest is a score of this round. The same choice
/// as rescoring all of them every round, with a fraction of the rescoring.
pub fn select_instances<S>(
    initial: &[f32],
    state: &mut S,
    max_results: usize,
    floor: impl Fn(Option<f32>) -> f32,
    rescore: impl Fn(usize, &S) -> f32,
    mut explain: impl FnMut(usize, &mut S),
) -> Vec<(usize, f32)> {
    // The hypotheses not taken, in order: (index, score, the round it was computed in; the
    // first round takes `initial`).
    let mut left: Vec<(usize, f32, usize)> = initial
        .iter()
        .enumerate()
        .map(|(i, &s)| (i, s, 0))
        .collect();
    let mut taken: Vec<(usize, f32)> = Vec::new();
    while taken.len() < max_results && !left.is_empty() {
        let round = taken.len();
        let at = loop {
            let (at, _) = left.iter().enumerate().fold((0, f32::MIN), |acc, (k, h)| {
                if h.1 > acc.1 {
                    (k, h.1)
                } else {
                    acc
                }
            });
            if left[at].2 == round {
                break at;
            }
            left[at] = (left[at].0, rescore(left[at].0, state), round);
        };
        let (i, s, _) = left.remove(at);
        if s < floor(taken.first().map(|t| t.1)) {
            break;
        }
        explain(i, state);
        taken.push((i, s));
    }
    taken
}

/// Matching options. Lengths are fractions of the model diameter D unless named otherwise.
#[derive(Clone, Debug, PartialEq)]
pub struct MatchParams {
    pub voting: VotingParams,
    /// Voxel size for the voting scene as a fraction of D (0 = the model's own sampling).
    pub scene_sampling_fraction: f32,
    /// Voxel size of the scene used for verification and ICP, fraction of D (0 = all points).
    pub refine_sampling_fraction: f32,
    /// Verification distance delta, fraction of D.
    pub verify_distance: f32,
    /// Largest direction difference (degrees) for a verified or ICP match; 180 = no check.
    pub max_direction_angle_deg: f32,
    /// Model points used per candidate in the coarse verification.
    pub verify_points: usize,
    /// Clustering: translation threshold as a fraction of D ...
    pub cluster_translation: f32,
    /// ... and geodesic rotation threshold in degrees.
    pub cluster_rotation_deg: f32,
    /// Only this many best clusters go on to instance selection.
    pub max_clusters: usize,
    /// Poses returned at most (top K).
    pub max_results: usize,
    /// Poses scoring below this are dropped, in [0, 1].
    pub min_score: f32,
    /// A further instance must score at least this fraction of the first one.
    pub instance_score_fraction: f32,
    /// Run ICP on the selected poses.
    pub refine: bool,
    pub icp_max_iterations: usize,
    /// ICP correspondence distance, fraction of D.
    pub icp_distance: f32,
}

impl Default for MatchParams {
    fn default() -> Self {
        MatchParams {
            voting: VotingParams::default(),
            scene_sampling_fraction: 0.0,
            refine_sampling_fraction: 0.01,
            verify_distance: 0.01,
            max_direction_angle_deg: 15.0,
            verify_points: 500,
            cluster_translation: 0.1,
            cluster_rotation_deg: 12.0,
            max_clusters: 64,
            max_results: 5,
            min_score: 0.05,
            instance_score_fraction: 0.5,
            refine: true,
            icp_max_iterations: 30,
            icp_distance: 0.05,
        }
    }
}

/// One found instance.
#[derive(Clone, Debug)]
pub struct Detection {
    /// Model -> scene.
    pub pose: Pose,
    /// Final verification score in [0, 1]: share of the view's model points explained.
    pub score: f32,
    /// Votes of the best peak in the pose's cluster.
    pub votes: u32,
    /// Summed votes of the cluster.
    pub cluster_votes: u32,
    /// Appearance model (view) of the winning peak.
    pub view: u32,
    pub icp_fitness: f32,
    pub icp_rmse: f32,
    pub icp_iterations: usize,
}

/// Milliseconds per stage of one call.
#[derive(Clone, Debug, Default)]
pub struct Timings {
    pub prepare_ms: f64,
    pub voting_ms: f64,
    pub verification_ms: f64,
    pub clustering_ms: f64,
    pub selection_ms: f64,
    pub refinement_ms: f64,
    pub total_ms: f64,
}

/// Result of [`detect`]: detections best first, and the candidates seen.
#[derive(Clone, Debug, Default)]
pub struct MatchOutcome {
    pub detections: Vec<Detection>,
    pub candidates: usize,
    pub clusters: usize,
    pub scene_points_voting: usize,
    pub timings: Timings,
}

impl MatchParams {
    fn validate(&self) -> Result<()> {
        let frac = |name: &'static str, v: f32, lo: f32, hi: f32| -> Result<()> {
            if v.is_finite() && v >= lo && v <= hi {
                Ok(())
            } else {
                Err(invalid(name, format!("must be in [{lo}, {hi}], got {v}")))
            }
        };
        frac("ref_fraction", self.voting.ref_fraction, 1e-6, 1.0)?;
        frac(
            "referred_fraction",
            self.voting.referred_fraction,
            1e-6,
            1.0,
        )?;
        frac("peak_fraction", self.voting.peak_fraction, 0.0, 1.0)?;
        frac(
            "sign_tolerance_deg",
            self.voting.sign_tolerance_deg,
            0.0,
            90.0,
        )?;
        frac(
            "scene_sampling_fraction",
            self.scene_sampling_fraction,
            0.0,
            1.0,
        )?;
        frac(
            "refine_sampling_fraction",
            self.refine_sampling_fraction,
            0.0,
            1.0,
        )?;
        frac("verify_distance", self.verify_distance, 1e-6, 1.0)?;
        frac(
            "max_direction_angle_deg",
            self.max_direction_angle_deg,
            0.0,
            180.0,
        )?;
        frac("cluster_translation", self.cluster_translation, 0.0, 10.0)?;
        frac(
            "cluster_rotation_deg",
            self.cluster_rotation_deg,
            0.0,
            180.0,
        )?;
        frac("min_score", self.min_score, 0.0, 1.0)?;
        frac(
            "instance_score_fraction",
            self.instance_score_fraction,
            0.0,
            1.0,
        )?;
        frac("icp_distance", self.icp_distance, 1e-6, 10.0)?;
        if self.max_results == 0 {
            return Err(invalid("max_results", "must be at least 1"));
        }
        if self.verify_points == 0 || self.max_clusters == 0 {
            return Err(invalid(
                "verify_points",
                "verify_points and max_clusters must be at least 1",
            ));
        }
        Ok(())
    }
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Finds instances of `model` in a scene of points with unit directions of the model's kind
/// (normals for surface models, tangents for boundary models), in the model's unit.
/// Nothing found is an empty result, not an error.
pub fn detect(
    model: &PpfModel,
    points: &[Vec3],
    directions: &[Vec3],
    params: &MatchParams,
) -> Result<MatchOutcome> {
    let t_all = Instant::now();
    params.validate()?;
    if model.alpha_bins > 128 && params.voting.suppress_duplicate_votes {
        return Err(invalid(
            "suppress_duplicate_votes",
            format!(
                "needs at most 128 alpha bins, the model has {} (d_angle too small)",
                model.alpha_bins
            ),
        ));
    }
    let t = Instant::now();
    let full = SceneCloud::new(
        points.to_vec(),
        directions,
        model.params.kind,
        "scene_points",
        "scene_directions",
    )?;
    let d = model.diameter;
    let vote_voxel = if params.scene_sampling_fraction > 0.0 {
        params.scene_sampling_fraction
    } else {
        model.params.sampling_fraction.max(0.01)
    } * d;
    let voting_scene = full.subset(&voxel_downsample(&full.points, vote_voxel)?, "scene_points")?;
    let refine_scene = if params.refine_sampling_fraction > 0.0 {
        full.subset(
            &voxel_downsample(&full.points, params.refine_sampling_fraction * d)?,
            "scene_points",
        )?
    } else {
        full
    };
    let mut out = MatchOutcome {
        scene_points_voting: voting_scene.len(),
        ..Default::default()
    };
    out.timings.prepare_ms = ms(t);

    let t = Instant::now();
    let cands = vote(
        model,
        &voting_scene.points,
        &voting_scene.directions,
        &voting_scene.tree,
        &params.voting,
    );
    out.candidates = cands.len();
    out.timings.voting_ms = ms(t);

    let t = Instant::now();
    let min_cos = params.max_direction_angle_deg.to_radians().cos();
    let rule = VerifyRule {
        distance: params.verify_distance * d,
        min_direction_cos: if params.max_direction_angle_deg >= 180.0 {
            -1.0
        } else {
            min_cos
        },
    };
    let view_pts: Vec<Vec<usize>> = (0..model.n_views()).map(|v| model.view_points(v)).collect();
    let coarse_pts: Vec<Vec<usize>> = view_pts
        .iter()
        .map(|v| even_subset(v, params.verify_points))
        .collect();
    let scores: Vec<f32> = cands
        .par_iter()
        .map(|c| {
            score(
                model,
                &coarse_pts[c.view as usize],
                &c.pose,
                &refine_scene,
                &rule,
                None,
                None,
            )
        })
        .collect();
    out.timings.verification_ms = ms(t);

    let t = Instant::now();
    let mut order: Vec<usize> = (0..cands.len()).collect();
    order.sort_by(|&a, &b| {
        scores[b]
            .total_cmp(&scores[a])
            .then(cands[b].votes.cmp(&cands[a].votes))
            .then(a.cmp(&b))
    });
    let poses: Vec<Pose> = cands.iter().map(|c| c.pose).collect();
    let crule = ClusterRule {
        max_translation: (params.cluster_translation * d) as f64,
        max_rotation: (params.cluster_rotation_deg as f64).to_radians(),
    };
    let clusters = greedy_clusters(&poses, &order, &crule);
    out.clusters = clusters.len();
    // Per cluster: its best-verified pose, or the score-weighted mean of its members when
    // that verifies better.
    struct Hyp {
        pose: Pose,
        score: f32,
        votes: u32,
        cluster_votes: u32,
        view: u32,
    }
    let hyps: Vec<Hyp> = clusters
        .iter()
        .take(params.max_clusters)
        .map(|c| {
            let lead = &cands[c[0]];
            let mut best = Hyp {
                pose: lead.pose,
                score: scores[c[0]],
                votes: lead.votes,
                cluster_votes: c.iter().map(|&i| cands[i].votes).sum(),
                view: lead.view,
            };
            if c.len() > 1 {
                let ps: Vec<Pose> = c.iter().map(|&i| cands[i].pose).collect();
                let ws: Vec<f64> = c.iter().map(|&i| scores[i] as f64 + 1e-6).collect();
                if let Some(m) = mean_pose(&ps, &ws) {
                    let s = score(
                        model,
                        &coarse_pts[lead.view as usize],
                        &m,
                        &refine_scene,
                        &rule,
                        None,
                        None,
                    );
                    if s > best.score {
                        best.pose = m;
                        best.score = s;
                    }
                }
            }
            best
        })
        .collect();
    out.timings.clustering_ms = ms(t);

    // Multi-instance selection: take the best, mark the scene points it explains, rescore.
    let t = Instant::now();
    let mut explained = vec![false; refine_scene.len()];
    let initial: Vec<f32> = hyps.iter().map(|h| h.score).collect();
    let chosen = select_instances(
        &initial,
        &mut explained,
        params.max_results,
        |first| {
            first.map_or(params.min_score, |f| {
                (f * params.instance_score_fraction).max(params.min_score)
            })
        },
        |i, explained| {
            let h = &hyps[i];
            score(
                model,
                &coarse_pts[h.view as usize],
                &h.pose,
                &refine_scene,
                &rule,
                Some(explained),
                None,
            )
        },
        |i, explained| {
            let h = &hyps[i];
            let mut matched = Vec::new();
            score(
                model,
                &view_pts[h.view as usize],
                &h.pose,
                &refine_scene,
                &rule,
                None,
                Some(&mut matched),
            );
            for j in matched {
                explained[j] = true;
            }
        },
    );
    let mut taken: Vec<Option<Hyp>> = hyps.into_iter().map(Some).collect();
    let selected: Vec<Hyp> = chosen
        .iter()
        .map(|&(i, s)| Hyp {
            score: s,
            ..taken[i].take().expect("each hypothesis is selected once")
        })
        .collect();
    out.timings.selection_ms = ms(t);

    let t = Instant::now();
    // Each selected hypothesis refined on its own, in parallel; collected in order.
    let refined: Result<Vec<Detection>> = selected
        .par_iter()
        .map(|h| {
            let idx = &view_pts[h.view as usize];
            let mut det = Detection {
                pose: h.pose,
                score: h.score,
                votes: h.votes,
                cluster_votes: h.cluster_votes,
                view: h.view,
                icp_fitness: 0.0,
                icp_rmse: 0.0,
                icp_iterations: 0,
            };
            if params.refine {
                let src: Vec<Vec3> = idx.iter().map(|&i| model.points[i]).collect();
                let dirs: Vec<Vec3> = idx.iter().map(|&i| model.directions[i]).collect();
                let method = if model.params.kind == FeatureKind::Surface {
                    IcpMethod::PointToPlane
                } else {
                    IcpMethod::PointToPoint
                };
                let ip = IcpParams {
                    method,
                    max_iterations: params.icp_max_iterations,
                    max_correspondence_distance: params.icp_distance * d,
                    min_direction_cos: rule.min_direction_cos,
                    ..Default::default()
                };
                let r = icp(&src, &dirs, model.params.kind, &refine_scene, &h.pose, &ip)?;
                det.pose = r.pose;
                det.icp_fitness = r.fitness;
                det.icp_rmse = r.inlier_rmse;
                det.icp_iterations = r.iterations;
            }
            // ICP may have turned the pose towards another view.
            det.view = model.seen_view(&det.pose);
            let idx = &view_pts[det.view as usize];
            det.score = score(model, idx, &det.pose, &refine_scene, &rule, None, None);
            Ok(det)
        })
        .collect();
    let mut dets = refined?;
    dets.sort_by(|a, b| b.score.total_cmp(&a.score).then(b.votes.cmp(&a.votes)));
    // Two hypotheses that ICP brought to one pose are one instance: keep the better.
    let final_poses: Vec<Pose> = dets.iter().map(|x| x.pose).collect();
    let order: Vec<usize> = (0..dets.len()).collect();
    let mut keep = vec![false; dets.len()];
    for c in greedy_clusters(&final_poses, &order, &crule) {
        keep[c[0]] = true;
    }
    let mut kept = keep.iter();
    dets.retain(|_| *kept.next().expect("one flag per detection"));
    out.timings.refinement_ms = ms(t);
    out.detections = dets;
    out.timings.total_ms = ms(t_all);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Hypotheses that each cover some of `n` points: a score is the share of its points not
    /// yet explained (few points, so that many scores tie).
    fn covers(rng: &mut ChaCha8Rng, hyps: usize, n: usize) -> Vec<Vec<usize>> {
        (0..hyps)
            .map(|_| (0..n).filter(|_| rng.random_bool(0.3)).collect())
            .collect()
    }

    fn share(cover: &[usize], explained: &[bool], n: usize) -> f32 {
        cover.iter().filter(|&&j| !explained[j]).count() as f32 / n as f32
    }

    /// The selection as it was: every hypothesis rescored every round.
    fn rescoring_all(
        covers: &[Vec<usize>],
        n: usize,
        max_results: usize,
        floor: impl Fn(Option<f32>) -> f32,
    ) -> Vec<(usize, f32)> {
        let mut explained = vec![false; n];
        let mut left: Vec<(usize, f32)> = covers
            .iter()
            .enumerate()
            .map(|(i, c)| (i, share(c, &explained, n)))
            .collect();
        let mut taken: Vec<(usize, f32)> = Vec::new();
        while taken.len() < max_results && !left.is_empty() {
            if !taken.is_empty() {
                for h in left.iter_mut() {
                    h.1 = share(&covers[h.0], &explained, n);
                }
            }
            let (at, _) = left.iter().enumerate().fold((0, f32::MIN), |acc, (k, h)| {
                if h.1 > acc.1 {
                    (k, h.1)
                } else {
                    acc
                }
            });
            let (i, s) = left.remove(at);
            if s < floor(taken.first().map(|t| t.1)) {
                break;
            }
            for &j in &covers[i] {
                explained[j] = true;
            }
            taken.push((i, s));
        }
        taken
    }

    #[test]
    fn rescoring_only_the_best_bound_selects_as_rescoring_all() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut rescored = 0usize;
        for case in 0..300 {
            let (hyps, n) = (rng.random_range(0..40), rng.random_range(1..30));
            let covers = covers(&mut rng, hyps, n);
            let max_results = rng.random_range(1..12);
            let fraction = [0.0f32, 0.5, 0.9][case % 3];
            let floor = |first: Option<f32>| first.map_or(0.05, |f: f32| (f * fraction).max(0.05));
            let initial: Vec<f32> = covers
                .iter()
                .map(|c| share(c, &vec![false; n], n))
                .collect();
            let mut explained = vec![false; n];
            let calls = std::cell::Cell::new(0usize);
            let lazy = select_instances(
                &initial,
                &mut explained,
                max_results,
                floor,
                |i, e: &Vec<bool>| {
                    calls.set(calls.get() + 1);
                    share(&covers[i], e, n)
                },
                |i, e: &mut Vec<bool>| covers[i].iter().for_each(|&j| e[j] = true),
            );
            assert_eq!(
                lazy,
                rescoring_all(&covers, n, max_results, floor),
                "case {case}"
            );
            rescored += calls.get();
        }
        // It rescored something (the rounds after the first), so the bound was put to use.
        assert!(rescored > 0);
    }
}

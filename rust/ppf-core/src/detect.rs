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
    let mut hyps: Vec<Hyp> = clusters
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
    let mut selected: Vec<Hyp> = Vec::new();
    let mut first_score = None;
    while selected.len() < params.max_results && !hyps.is_empty() {
        if !selected.is_empty() {
            let rescored: Vec<f32> = hyps
                .par_iter()
                .map(|h| {
                    score(
                        model,
                        &coarse_pts[h.view as usize],
                        &h.pose,
                        &refine_scene,
                        &rule,
                        Some(&explained),
                        None,
                    )
                })
                .collect();
            for (h, s) in hyps.iter_mut().zip(rescored) {
                h.score = s;
            }
        }
        let (bi, _) = hyps.iter().enumerate().fold((0, f32::MIN), |acc, (i, h)| {
            if h.score > acc.1 {
                (i, h.score)
            } else {
                acc
            }
        });
        let best = hyps.remove(bi);
        let floor = first_score.map_or(params.min_score, |f: f32| {
            (f * params.instance_score_fraction).max(params.min_score)
        });
        if best.score < floor {
            break;
        }
        first_score.get_or_insert(best.score);
        let mut matched = Vec::new();
        score(
            model,
            &view_pts[best.view as usize],
            &best.pose,
            &refine_scene,
            &rule,
            None,
            Some(&mut matched),
        );
        for j in matched {
            explained[j] = true;
        }
        selected.push(best);
    }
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

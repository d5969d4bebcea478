//! # ppf-core
//!
//! The geometric engine of ppf-meam: point pair features (S2S on surface normals, B2B-TL on
//! boundary tangent lines), a hash table over appearance models (views), voting, verification,
//! clustering, ICP, and the model file. Pure Rust; the Python package binds it.
//!
//! Conventions: points are `[f32; 3]` in the model's unit; poses are `Isometry3<f64>` mapping
//! model coordinates into the scene frame; parallel work uses the caller's rayon pool and gives
//! the same result whatever its size.
//!
//! # Example
//! ```
//! use ppf_core::{detect, FeatureKind, MatchParams, ModelParams, PpfModel};
//! // A small asymmetric "L" of boundary points with tangents along the edges.
//! let mut pts = Vec::new();
//! let mut dirs = Vec::new();
//! for i in 0..40 { pts.push([i as f32, 0.0, 0.0]); dirs.push([1.0, 0.0, 0.0]); }
//! for i in 1..20 { pts.push([0.0, i as f32, 0.0]); dirs.push([0.0, 1.0, 0.0]); }
//! for i in 1..10 { pts.push([0.0, 0.0, i as f32]); dirs.push([0.0, 0.0, 1.0]); }
//! let params = ModelParams { kind: FeatureKind::Boundary, sampling_fraction: 0.0, ..Default::default() };
//! let model = PpfModel::build(&pts, &dirs, None, params, "mm").unwrap();
//! let found = detect(&model, &pts, &dirs, &MatchParams::default()).unwrap();
//! assert!(found.detections[0].pose.translation.vector.norm() < 1.0);
//! ```

pub mod cluster;
pub mod detect;
pub mod error;
pub mod features;
pub mod geometry;
pub mod icp;
pub mod image_score;
pub mod model;
pub mod model_file;
pub mod pointset;
pub mod raster;
pub mod raycast;
pub mod refine;
pub mod scene;
pub mod shading;
pub mod spatial;
pub mod thinning;
pub mod verify;
pub mod voting;

pub use detect::{detect, Detection, MatchOutcome, MatchParams, Timings};
pub use error::{CoreError, Result};
pub use features::FeatureKind;
pub use geometry::{Pose, Vec3};
pub use icp::{icp, IcpMethod, IcpParams, IcpResult};
pub use model::{ModelParams, PpfModel, ViewSpec};
pub use refine::{refine_poses, RefineParams, RefineTargets, Refined, SurfaceSamples};
pub use scene::SceneCloud;
pub use voting::VotingParams;

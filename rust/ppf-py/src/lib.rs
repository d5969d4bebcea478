//! Python bindings of ppf-core: numpy arrays in, owned arrays out, the GIL released around
//! every piece of heavy work, core errors mapped to Python exceptions.

use numpy::ndarray::{Array1, Array2, Array3, ArrayView, Dimension};
use numpy::{
    IntoPyArray, PyArray1, PyArray2, PyArray3, PyArrayDescrMethods, PyArrayMethods,
    PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3, PyUntypedArray, PyUntypedArrayMethods,
};
use ppf_core::geometry::{pose_from_matrix, pose_to_matrix};
use ppf_core::{
    CoreError, FeatureKind, IcpMethod, IcpParams, MatchParams, ModelParams, PpfModel, SceneCloud,
    Vec3, ViewSpec, VotingParams,
};
use pyo3::create_exception;
use pyo3::exceptions::{PyOSError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict};
use std::borrow::Cow;
use std::sync::{Arc, Mutex, OnceLock};

create_exception!(
    _core,
    InvalidInputError,
    PyValueError,
    "An argument has the wrong shape, type, range or content."
);
create_exception!(
    _core,
    ModelFileError,
    PyValueError,
    "A model file is not a ppf-meam model, is damaged, or is from a newer version."
);
create_exception!(
    _core,
    InternalError,
    PyRuntimeError,
    "The Rust core failed where it never should: a bug in ppf-meam (please report it with the input)."
);

/// Runs `f`, a panic (a bug in the core, on this thread or a worker's) coming back as
/// InternalError: past the boundary pyo3 would raise PanicException, a BaseException that a
/// robot cell's `except Exception` does not catch.
fn guarded<R>(f: impl FnOnce() -> R) -> PyResult<R> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)).map_err(|payload| {
        let what = payload
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "no message".into());
        InternalError::new_err(format!(
            "the Rust core failed (a bug in ppf-meam; please report it with the input): {what}"
        ))
    })
}

fn to_py(e: CoreError) -> PyErr {
    match e {
        CoreError::InvalidInput { .. } => InvalidInputError::new_err(e.to_string()),
        CoreError::ModelFile { .. } => ModelFileError::new_err(e.to_string()),
        CoreError::Io { path, source } => match source.raw_os_error() {
            // OSError(errno, strerror, filename) is Python's own form: it becomes the errno's
            // subclass (PermissionError, FileNotFoundError, IsADirectoryError, ...).
            Some(code) => {
                let text = source.to_string();
                let reason = text
                    .strip_suffix(&format!(" (os error {code})"))
                    .unwrap_or(&text)
                    .to_string();
                PyOSError::new_err((code, reason, path))
            }
            None => PyOSError::new_err(format!("i/o error on {path}: {source}")),
        },
    }
}

fn bad(argument: &str, message: impl std::fmt::Display) -> PyErr {
    InvalidInputError::new_err(format!("invalid argument `{argument}`: {message}"))
}

/// The most threads a call may ask for (as the Python side's `MAX_THREADS`).
const MAX_THREADS: usize = 256;
/// Pools kept for reuse, the most recently used first: a program that tries many thread
/// counts keeps only these (each pool's threads live as long as it does).
const KEPT_POOLS: usize = 4;

/// The kept pools with their thread counts, the most recently used first.
type PoolList = Vec<(usize, Arc<rayon::ThreadPool>)>;

/// A rayon pool per thread count, kept for the next call: results never depend on the count,
/// only speed. Only the `KEPT_POOLS` last used are kept; a pool dropped from them ends its
/// threads once the calls still running on it are done.
fn with_pool<R: Send>(num_threads: usize, f: impl FnOnce() -> R + Send) -> PyResult<R> {
    static POOLS: OnceLock<Mutex<PoolList>> = OnceLock::new();
    if num_threads > MAX_THREADS {
        return Err(bad(
            "num_threads",
            format!("at most {MAX_THREADS}, got {num_threads}"),
        ));
    }
    let n = if num_threads == 0 {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    } else {
        num_threads
    };
    let pool = {
        let mut pools = POOLS
            .get_or_init(Default::default)
            .lock()
            .map_err(|_| PyValueError::new_err("thread pool registry poisoned"))?;
        let pool = match pools.iter().position(|(count, _)| *count == n) {
            Some(i) => pools.remove(i).1,
            None => Arc::new(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(n)
                    .build()
                    .map_err(|e| bad("num_threads", e))?,
            ),
        };
        pools.insert(0, (n, pool.clone()));
        pools.truncate(KEPT_POOLS);
        pool
    };
    guarded(|| pool.install(f))
}

fn points_of(a: &PyReadonlyArray2<f32>, name: &str) -> PyResult<Vec<Vec3>> {
    let v = a.as_array();
    if v.ncols() != 3 {
        return Err(bad(
            name,
            format!("expected shape (N, 3), got {:?}", v.shape()),
        ));
    }
    if a.is_c_contiguous() {
        if let Ok(flat) = a.as_slice() {
            // Row-major: a straight copy, far faster than walking rows for large clouds.
            return Ok(flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect());
        }
    }
    Ok(v.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect())
}

fn vecs_to_array(v: &[Vec3]) -> Array2<f32> {
    Array2::from_shape_fn((v.len(), 3), |(i, j)| v[i][j])
}

fn kind_of(kind: &str) -> PyResult<FeatureKind> {
    match kind {
        "surface" => Ok(FeatureKind::Surface),
        "boundary" => Ok(FeatureKind::Boundary),
        other => Err(bad(
            "kind",
            format!("expected \"surface\" or \"boundary\", got {other:?}"),
        )),
    }
}

fn kind_name(kind: FeatureKind) -> &'static str {
    match kind {
        FeatureKind::Surface => "surface",
        FeatureKind::Boundary => "boundary",
    }
}

/// A rigid transform from a 4x4 matrix; `what` (empty, or ending in a space) names it in the error.
fn rigid_of(
    v: numpy::ndarray::ArrayView2<f64>,
    name: &str,
    what: &str,
) -> PyResult<ppf_core::Pose> {
    let m: [[f64; 4]; 4] = std::array::from_fn(|i| std::array::from_fn(|j| v[(i, j)]));
    pose_from_matrix(&m, 1e-4).ok_or_else(|| {
        bad(name, format!("{what}is not a rigid transform (rotation block must be orthonormal with det +1, last row 0 0 0 1)"))
    })
}

fn pose_of(a: &PyReadonlyArray2<f64>, name: &str) -> PyResult<ppf_core::Pose> {
    let v = a.as_array();
    if v.shape() != [4, 4] {
        return Err(bad(
            name,
            format!("expected a 4x4 matrix, got shape {:?}", v.shape()),
        ));
    }
    rigid_of(v, name, "")
}

/// What `refine_poses` takes for its image term: camera matrix, distortion, camera <- sensor,
/// edge map, distance map, reach (fraction of D) and weight.
type ImageArgs<'py> = (
    PyReadonlyArray2<'py, f64>,
    PyReadonlyArray1<'py, f64>,
    PyReadonlyArray2<'py, f64>,
    PyReadonlyArray2<'py, bool>,
    PyReadonlyArray2<'py, f32>,
    f32,
    f64,
);

/// (N, 4, 4) rigid transforms.
fn poses_of(a: &PyReadonlyArray3<f64>, name: &str) -> PyResult<Vec<ppf_core::Pose>> {
    let a = a.as_array();
    if a.shape()[1..] != [4, 4] {
        return Err(bad(
            name,
            format!("expected shape (N, 4, 4), got {:?}", a.shape()),
        ));
    }
    a.outer_iter()
        .enumerate()
        .map(|(k, m)| rigid_of(m, name, &format!("pose {k} ")))
        .collect()
}

/// Runs `f` on the camera (camera matrix, distortion) and the edge image (edge map,
/// distance map) without the GIL, in a pool of `num_threads`.
fn on_edge_image<T: Send>(
    py: Python<'_>,
    (camera_matrix, dist): (&PyReadonlyArray2<f64>, &PyReadonlyArray1<f64>),
    (edges, edge_distance): (&PyReadonlyArray2<bool>, &PyReadonlyArray2<f32>),
    num_threads: usize,
    f: impl FnOnce(
            &ppf_core::image_score::Camera,
            &ppf_core::image_score::EdgeImage,
        ) -> ppf_core::Result<T>
        + Send,
) -> PyResult<T> {
    let camera = camera_of(camera_matrix, dist)?;
    let (width, height, edges, distance) = edge_maps(edges, edge_distance)?;
    py.detach(|| {
        with_pool(num_threads, || {
            let image = ppf_core::image_score::EdgeImage {
                width,
                height,
                edges,
                distance,
            };
            f(&camera, &image)
        })
    })?
    .map_err(to_py)
}

/// A pinhole camera from a 3x3 camera matrix and OpenCV's five distortion coefficients.
fn camera_of(
    camera_matrix: &PyReadonlyArray2<f64>,
    dist: &PyReadonlyArray1<f64>,
) -> PyResult<ppf_core::image_score::Camera> {
    let k = camera_matrix.as_array();
    if k.shape() != [3, 3] {
        return Err(bad(
            "camera_matrix",
            format!("expected 3x3, got {:?}", k.shape()),
        ));
    }
    let d = dist.as_array();
    if d.len() != 5 {
        return Err(bad(
            "dist",
            format!("expected 5 coefficients, got {}", d.len()),
        ));
    }
    Ok(ppf_core::image_score::Camera {
        fx: k[(0, 0)],
        fy: k[(1, 1)],
        cx: k[(0, 2)],
        cy: k[(1, 2)],
        dist: [d[0], d[1], d[2], d[3], d[4]],
    })
}

/// An edge map and its distance map, borrowed as row-major slices: (width, height, edges,
/// distances). Not copied: a frame's maps are megabytes and they are read per candidate
/// batch. (numpy's as_slice also takes Fortran order, which would be read transposed.)
fn edge_maps<'a>(
    edges: &'a PyReadonlyArray2<'a, bool>,
    edge_distance: &'a PyReadonlyArray2<'a, f32>,
) -> PyResult<(usize, usize, &'a [bool], &'a [f32])> {
    let (e, dm) = (edges.as_array(), edge_distance.as_array());
    if e.shape() != dm.shape() {
        return Err(bad(
            "edge_distance",
            format!(
                "must match the edge map's shape {:?}, got {:?}",
                e.shape(),
                dm.shape()
            ),
        ));
    }
    if !edges.is_c_contiguous() || !edge_distance.is_c_contiguous() {
        return Err(bad(
            "edges",
            "the edge and distance maps must be C-contiguous (np.ascontiguousarray)",
        ));
    }
    let edges_v = edges
        .as_slice()
        .map_err(|_| bad("edges", "must be C-contiguous"))?;
    let dist_v = edge_distance
        .as_slice()
        .map_err(|_| bad("edge_distance", "must be C-contiguous"))?;
    Ok((e.ncols(), e.nrows(), edges_v, dist_v))
}

/// Poses stacked as an (N, 4, 4) array.
fn poses_array<'a>(poses: impl ExactSizeIterator<Item = &'a ppf_core::Pose>) -> Array3<f64> {
    let mut out = Array3::<f64>::zeros((poses.len(), 4, 4));
    for (mut slot, p) in out.outer_iter_mut().zip(poses) {
        slot.assign(&pose_array(p));
    }
    out
}

fn pose_array(p: &ppf_core::Pose) -> Array2<f64> {
    let m = pose_to_matrix(p);
    Array2::from_shape_fn((4, 4), |(i, j)| m[i][j])
}

/// A built point-pair-feature model (immutable).
#[pyclass(frozen, module = "ppf_meam._core", name = "PpfModel")]
struct PyPpfModel {
    inner: Arc<PpfModel>,
    library_version: String,
}

#[pymethods]
impl PyPpfModel {
    /// Builds a model; see `ppf_meam.PPFModel.build` for the documented front.
    #[staticmethod]
    #[pyo3(signature = (points, directions, views, view_directions, kind, tau_d, d_angle_deg, sampling_fraction, diameter, units, num_threads, library_version))]
    #[allow(clippy::too_many_arguments)]
    fn build(
        py: Python<'_>,
        points: PyReadonlyArray2<f32>,
        directions: PyReadonlyArray2<f32>,
        views: Option<PyReadonlyArray1<u32>>,
        view_directions: Option<PyReadonlyArray2<f32>>,
        kind: &str,
        tau_d: f32,
        d_angle_deg: f32,
        sampling_fraction: f32,
        diameter: Option<f32>,
        units: &str,
        num_threads: usize,
        library_version: String,
    ) -> PyResult<Self> {
        let pts = points_of(&points, "points")?;
        let dirs = points_of(&directions, "directions")?;
        let views: Option<Vec<u32>> = views.map(|v| v.as_array().to_vec());
        let view_dirs = match (&views, view_directions) {
            (Some(_), Some(d)) => Some(points_of(&d, "view_directions")?),
            (None, None) => None,
            _ => {
                return Err(bad(
                    "view_directions",
                    "give `views` and `view_directions` together (or neither)",
                ))
            }
        };
        let params = ModelParams {
            kind: kind_of(kind)?,
            tau_d,
            d_angle: d_angle_deg.to_radians(),
            sampling_fraction,
            diameter,
        };
        let units = units.to_string();
        let model = py
            .detach(|| {
                with_pool(num_threads, || {
                    let spec = views.as_deref().zip(view_dirs.as_deref()).map(
                        |(point_view, directions)| ViewSpec {
                            point_view,
                            directions,
                        },
                    );
                    PpfModel::build(&pts, &dirs, spec, params, &units)
                })
            })?
            .map_err(to_py)?;
        Ok(PyPpfModel {
            inner: Arc::new(model),
            library_version,
        })
    }

    /// Reads a model file; damaged, foreign or newer files raise ModelFileError.
    #[staticmethod]
    fn load(py: Python<'_>, path: std::path::PathBuf) -> PyResult<Self> {
        let (model, info) = py
            .detach(|| guarded(|| ppf_core::model_file::load(&path)))?
            .map_err(to_py)?;
        Ok(PyPpfModel {
            inner: Arc::new(model),
            library_version: info.library_version,
        })
    }

    /// The model file's bytes (what `save` writes): for pickling.
    fn to_bytes<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyBytes>> {
        let m = self.inner.clone();
        let v = self.library_version.clone();
        let bytes = py.detach(|| guarded(|| ppf_core::model_file::to_bytes(&m, &v)))?;
        Ok(PyBytes::new(py, &bytes))
    }

    /// A model from a model file's bytes; damaged, foreign or newer ones raise ModelFileError.
    #[staticmethod]
    fn from_bytes(py: Python<'_>, data: &[u8]) -> PyResult<Self> {
        let (model, info) = py
            .detach(|| guarded(|| ppf_core::model_file::from_bytes(data)))?
            .map_err(|message| ModelFileError::new_err(format!("model bytes: {message}")))?;
        Ok(PyPpfModel {
            inner: Arc::new(model),
            library_version: info.library_version,
        })
    }

    /// Writes the model atomically (temporary file + rename).
    fn save(&self, py: Python<'_>, path: std::path::PathBuf) -> PyResult<()> {
        let m = self.inner.clone();
        let v = self.library_version.clone();
        py.detach(|| guarded(|| ppf_core::model_file::save(&m, &path, &v)))?
            .map_err(to_py)
    }

    #[getter]
    fn kind(&self) -> &'static str {
        kind_name(self.inner.params.kind)
    }
    #[getter]
    fn diameter(&self) -> f32 {
        self.inner.diameter
    }
    #[getter]
    fn units(&self) -> String {
        self.inner.units.clone()
    }
    #[getter]
    fn tau_d(&self) -> f32 {
        self.inner.params.tau_d
    }
    #[getter]
    fn d_angle_deg(&self) -> f32 {
        self.inner.params.d_angle.to_degrees()
    }
    #[getter]
    fn sampling_fraction(&self) -> f32 {
        self.inner.params.sampling_fraction
    }
    #[getter]
    fn n_points(&self) -> usize {
        self.inner.points.len()
    }
    #[getter]
    fn n_views(&self) -> u32 {
        self.inner.n_views()
    }
    #[getter]
    fn n_entries(&self) -> usize {
        self.inner.table.len()
    }
    #[getter]
    fn n_keys(&self) -> usize {
        self.inner.table.keys.len()
    }
    #[getter]
    fn library_version(&self) -> String {
        self.library_version.clone()
    }
    #[getter]
    fn format_version(&self) -> u32 {
        ppf_core::model_file::FORMAT_VERSION
    }
    #[getter]
    fn points<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        vecs_to_array(&self.inner.points).into_pyarray(py)
    }
    #[getter]
    fn directions<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        vecs_to_array(&self.inner.directions).into_pyarray(py)
    }
    /// Centre of the points' bounding box, where the views look at.
    #[getter]
    fn centre(&self) -> [f32; 3] {
        self.inner.centre
    }
    #[getter]
    fn view_directions<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f32>> {
        vecs_to_array(&self.inner.view_directions).into_pyarray(py)
    }
    /// Ids of the points view `view` shows, ascending.
    fn view_points<'py>(&self, py: Python<'py>, view: u32) -> PyResult<Bound<'py, PyArray1<u32>>> {
        let v = self.inner.views.get(view as usize).ok_or_else(|| {
            bad(
                "view",
                format!(
                    "must be below the model's {} views, got {view}",
                    self.inner.views.len()
                ),
            )
        })?;
        Ok(Array1::from_vec(v.clone()).into_pyarray(py))
    }
    /// The view whose camera direction is nearest to a viewer at the origin of the frame
    /// `pose` (4x4, model -> that frame) maps the model into.
    fn seen_view(&self, pose: PyReadonlyArray2<f64>) -> PyResult<u32> {
        Ok(self.inner.seen_view(&pose_of(&pose, "pose")?))
    }

    /// Finds the model in a scene; returns a dict of arrays (see `ppf_meam.PPFModel.match`).
    #[pyo3(signature = (points, directions, *, ref_fraction, referred_fraction, spread_keys, spread_alpha, suppress_duplicate_votes, peak_fraction, max_peaks_per_reference, sign_tolerance_deg, max_entries_per_key, scene_sampling_fraction, refine_sampling_fraction, verify_distance, max_direction_angle_deg, verify_points, cluster_translation, cluster_rotation_deg, max_clusters, max_results, min_score, instance_score_fraction, refine, icp_max_iterations, icp_distance, num_threads))]
    #[allow(clippy::too_many_arguments)]
    fn detect<'py>(
        &self,
        py: Python<'py>,
        points: PyReadonlyArray2<f32>,
        directions: PyReadonlyArray2<f32>,
        ref_fraction: f32,
        referred_fraction: f32,
        spread_keys: bool,
        spread_alpha: bool,
        suppress_duplicate_votes: bool,
        peak_fraction: f32,
        max_peaks_per_reference: usize,
        sign_tolerance_deg: f32,
        max_entries_per_key: usize,
        scene_sampling_fraction: f32,
        refine_sampling_fraction: f32,
        verify_distance: f32,
        max_direction_angle_deg: f32,
        verify_points: usize,
        cluster_translation: f32,
        cluster_rotation_deg: f32,
        max_clusters: usize,
        max_results: usize,
        min_score: f32,
        instance_score_fraction: f32,
        refine: bool,
        icp_max_iterations: usize,
        icp_distance: f32,
        num_threads: usize,
    ) -> PyResult<Bound<'py, PyDict>> {
        let pts = points_of(&points, "points")?;
        let dirs = points_of(&directions, "directions")?;
        let params = MatchParams {
            voting: VotingParams {
                ref_fraction,
                referred_fraction,
                spread_keys,
                spread_alpha,
                suppress_duplicate_votes,
                peak_fraction,
                max_peaks_per_reference,
                sign_tolerance_deg,
                max_entries_per_key,
            },
            scene_sampling_fraction,
            refine_sampling_fraction,
            verify_distance,
            max_direction_angle_deg,
            verify_points,
            cluster_translation,
            cluster_rotation_deg,
            max_clusters,
            max_results,
            min_score,
            instance_score_fraction,
            refine,
            icp_max_iterations,
            icp_distance,
        };
        let model = self.inner.clone();
        let out = py
            .detach(|| {
                with_pool(num_threads, || {
                    ppf_core::detect(&model, &pts, &dirs, &params)
                })
            })?
            .map_err(to_py)?;
        let dict = PyDict::new(py);
        dict.set_item(
            "poses",
            poses_array(out.detections.iter().map(|d| &d.pose)).into_pyarray(py),
        )?;
        let col = |f: &dyn Fn(&ppf_core::Detection) -> f64| {
            Array1::from_iter(out.detections.iter().map(f))
        };
        dict.set_item("scores", col(&|d| d.score as f64).into_pyarray(py))?;
        dict.set_item(
            "votes",
            Array1::from_iter(out.detections.iter().map(|d| d.votes as i64)).into_pyarray(py),
        )?;
        dict.set_item(
            "cluster_votes",
            Array1::from_iter(out.detections.iter().map(|d| d.cluster_votes as i64))
                .into_pyarray(py),
        )?;
        dict.set_item(
            "views",
            Array1::from_iter(out.detections.iter().map(|d| d.view as i64)).into_pyarray(py),
        )?;
        dict.set_item(
            "icp_fitness",
            col(&|d| d.icp_fitness as f64).into_pyarray(py),
        )?;
        dict.set_item("icp_rmse", col(&|d| d.icp_rmse as f64).into_pyarray(py))?;
        dict.set_item(
            "icp_iterations",
            Array1::from_iter(out.detections.iter().map(|d| d.icp_iterations as i64))
                .into_pyarray(py),
        )?;
        dict.set_item("candidates", out.candidates)?;
        dict.set_item("clusters", out.clusters)?;
        dict.set_item("scene_points_voting", out.scene_points_voting)?;
        let t = &out.timings;
        let timings = PyDict::new(py);
        for (k, v) in [
            ("prepare", t.prepare_ms),
            ("voting", t.voting_ms),
            ("verification", t.verification_ms),
            ("clustering", t.clustering_ms),
            ("selection", t.selection_ms),
            ("refinement", t.refinement_ms),
            ("total", t.total_ms),
        ] {
            timings.set_item(k, v)?;
        }
        dict.set_item("timings_ms", timings)?;
        Ok(dict)
    }

    /// Second stage: polishes each of `starts` (N, 4, 4; model -> sensor, sensor at the
    /// origin) on the scene's surface and boundary; see `ppf_core::refine_poses`. Returns
    /// (poses (N, 4, 4), fitness (N,), rmse (N,), iterations (N,)).
    /// `image`: (camera matrix, distortion, camera <- sensor 4x4, edge map, distance map,
    /// reach (fraction of D), weight) adds the image's edges to the joint ICP (see
    /// `ppf_core::image_score::ImageTerm`); None leaves them out.
    #[pyo3(signature = (samples, targets, starts, *, coarse, rounds, coarse_distance, fine_distance, boundary_distance, max_shift, max_turn_deg, max_icp_points, coarse_icp_points, translation_tolerance, rotation_tolerance_deg, num_threads, coarse_icp_patience=0, image=None))]
    #[allow(clippy::too_many_arguments)]
    fn refine_poses<'py>(
        &self,
        py: Python<'py>,
        samples: &PySurfaceSamples,
        targets: &PyRefineTargets,
        starts: PyReadonlyArray3<f64>,
        coarse: bool,
        rounds: usize,
        coarse_distance: f32,
        fine_distance: f32,
        boundary_distance: f32,
        max_shift: f64,
        max_turn_deg: f64,
        max_icp_points: usize,
        coarse_icp_points: Option<usize>,
        translation_tolerance: f64,
        rotation_tolerance_deg: f64,
        num_threads: usize,
        coarse_icp_patience: usize,
        image: Option<ImageArgs<'py>>,
    ) -> PyResult<RefineOut<'py>> {
        if !(1..=100).contains(&rounds) {
            return Err(bad("rounds", format!("must be 1 to 100, got {rounds}")));
        }
        let poses = poses_of(&starts, "starts")?;
        let params = ppf_core::RefineParams {
            rounds,
            coarse_distance,
            fine_distance,
            boundary_distance,
            max_shift,
            max_turn: max_turn_deg.to_radians(),
            max_icp_points,
            coarse_icp_points,
            coarse_patience: coarse_icp_patience,
            translation_tolerance,
            rotation_tolerance: rotation_tolerance_deg.to_radians(),
        };
        let (model, samples, targets) = (&self.inner, &samples.inner, &targets.inner);
        let term = match &image {
            None => None,
            Some((camera_matrix, dist, cam_from_sensor, edges, edge_distance, reach, weight)) => {
                let (width, height, edges, distance) = edge_maps(edges, edge_distance)?;
                Some(ppf_core::image_score::ImageTerm {
                    camera: camera_of(camera_matrix, dist)?,
                    cam_from_sensor: pose_of(cam_from_sensor, "cam_from_sensor")?,
                    image: ppf_core::image_score::EdgeImage {
                        width,
                        height,
                        edges,
                        distance,
                    },
                    reach: *reach,
                    weight: *weight,
                })
            }
        };
        let out = py
            .detach(|| {
                with_pool(num_threads, || {
                    ppf_core::refine_poses(
                        model,
                        samples,
                        targets,
                        &poses,
                        coarse,
                        &params,
                        term.as_ref(),
                    )
                })
            })?
            .map_err(to_py)?;
        Ok((
            poses_array(out.iter().map(|r| &r.pose)).into_pyarray(py),
            Array1::from_iter(out.iter().map(|r| r.fitness as f64)).into_pyarray(py),
            Array1::from_iter(out.iter().map(|r| r.rmse as f64)).into_pyarray(py),
            Array1::from_iter(out.iter().map(|r| r.iterations as i64)).into_pyarray(py),
        ))
    }

    /// Image scores of `poses` (N, 4, 4; model -> camera) against an edge map (H, W) bool and
    /// its distance map (H, W) float32; see `ppf_core::image_score::edge_scores`.
    #[pyo3(signature = (poses, camera_matrix, dist, edges, edge_distance, tolerance_px, num_threads))]
    #[allow(clippy::too_many_arguments)]
    fn edge_scores<'py>(
        &self,
        py: Python<'py>,
        poses: PyReadonlyArray3<f64>,
        camera_matrix: PyReadonlyArray2<f64>,
        dist: PyReadonlyArray1<f64>,
        edges: PyReadonlyArray2<bool>,
        edge_distance: PyReadonlyArray2<f32>,
        tolerance_px: f32,
        num_threads: usize,
    ) -> PyResult<Bound<'py, PyArray1<f64>>> {
        let poses = poses_of(&poses, "poses")?;
        let model = &self.inner;
        let out = on_edge_image(
            py,
            (&camera_matrix, &dist),
            (&edges, &edge_distance),
            num_threads,
            |camera, image| {
                ppf_core::image_score::edge_scores(model, &poses, camera, image, tolerance_px)
            },
        )?;
        Ok(Array1::from_iter(out.into_iter().map(|x| x as f64)).into_pyarray(py))
    }

    /// `poses` (N, 4, 4; model -> camera) moved in the image plane onto the edge map's edges;
    /// see `ppf_core::image_score::align_in_image`.
    #[pyo3(signature = (poses, camera_matrix, dist, edges, edge_distance, reach, max_steps, num_threads))]
    #[allow(clippy::too_many_arguments)]
    fn align_in_image<'py>(
        &self,
        py: Python<'py>,
        poses: PyReadonlyArray3<f64>,
        camera_matrix: PyReadonlyArray2<f64>,
        dist: PyReadonlyArray1<f64>,
        edges: PyReadonlyArray2<bool>,
        edge_distance: PyReadonlyArray2<f32>,
        reach: f32,
        max_steps: usize,
        num_threads: usize,
    ) -> PyResult<Bound<'py, PyArray3<f64>>> {
        let poses = poses_of(&poses, "poses")?;
        let model = &self.inner;
        let out = on_edge_image(
            py,
            (&camera_matrix, &dist),
            (&edges, &edge_distance),
            num_threads,
            |camera, image| {
                ppf_core::image_score::align_in_image(
                    model, &poses, camera, image, reach, max_steps,
                )
            },
        )?;
        Ok(poses_array(out.iter()).into_pyarray(py))
    }

    fn __repr__(&self) -> String {
        let m = &self.inner;
        format!(
            "PpfModel(kind={:?}, points={}, views={}, entries={}, diameter={:.4} {}, tau_d={}, d_angle={:.2} deg)",
            kind_name(m.params.kind),
            m.points.len(),
            m.n_views(),
            m.table.len(),
            m.diameter,
            m.units,
            m.params.tau_d,
            m.params.d_angle.to_degrees()
        )
    }
}

type RefineOut<'py> = (
    Bound<'py, PyArray3<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray1<i64>>,
);

/// Samples of a part's whole surface with outward normals (model frame), for the second stage.
#[pyclass(frozen, module = "ppf_meam._core", name = "SurfaceSamples")]
struct PySurfaceSamples {
    inner: ppf_core::SurfaceSamples,
}

#[pymethods]
impl PySurfaceSamples {
    #[new]
    fn new(points: PyReadonlyArray2<f32>, normals: PyReadonlyArray2<f32>) -> PyResult<Self> {
        let p = points_of(&points, "surface_samples")?;
        let n = points_of(&normals, "surface_normals")?;
        Ok(PySurfaceSamples {
            inner: ppf_core::SurfaceSamples::new(p, &n).map_err(to_py)?,
        })
    }
}

/// A scene's surface (points, normals) and boundary (points, tangents), indexed once for
/// the second stage.
#[pyclass(frozen, module = "ppf_meam._core", name = "RefineTargets")]
struct PyRefineTargets {
    inner: ppf_core::RefineTargets,
}

#[pymethods]
impl PyRefineTargets {
    #[new]
    fn new(
        py: Python<'_>,
        surface_points: PyReadonlyArray2<f32>,
        surface_normals: PyReadonlyArray2<f32>,
        boundary_points: PyReadonlyArray2<f32>,
        boundary_tangents: PyReadonlyArray2<f32>,
    ) -> PyResult<Self> {
        let sp = points_of(&surface_points, "surface_points")?;
        let sn = points_of(&surface_normals, "surface_normals")?;
        let bp = points_of(&boundary_points, "boundary_points")?;
        let bt = points_of(&boundary_tangents, "boundary_tangents")?;
        let inner = py
            .detach(|| guarded(|| ppf_core::RefineTargets::new(sp, &sn, bp, &bt)))?
            .map_err(to_py)?;
        Ok(PyRefineTargets { inner })
    }
}

/// Indices of one representative point per voxel.
#[pyfunction]
#[pyo3(signature = (points, voxel_size, num_threads))]
fn voxel_downsample<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<f32>,
    voxel_size: f32,
    num_threads: usize,
) -> PyResult<Bound<'py, PyArray1<i64>>> {
    let pts = points_of(&points, "points")?;
    let idx = py
        .detach(|| {
            with_pool(num_threads, || {
                ppf_core::pointset::voxel_downsample(&pts, voxel_size)
            })
        })?
        .map_err(to_py)?;
    Ok(Array1::from_iter(idx.into_iter().map(|i| i as i64)).into_pyarray(py))
}

/// Normals of an organized (H, W, 3) cloud; NaN where none.
#[pyfunction]
#[pyo3(signature = (cloud, window, max_distance, viewpoint, num_threads))]
fn normals_organized<'py>(
    py: Python<'py>,
    cloud: PyReadonlyArray3<f32>,
    window: usize,
    max_distance: f32,
    viewpoint: [f32; 3],
    num_threads: usize,
) -> PyResult<Bound<'py, PyArray3<f32>>> {
    let v = cloud.as_array();
    let (h, w, c) = v.dim();
    if c != 3 {
        return Err(bad(
            "cloud",
            format!("expected shape (H, W, 3), got {:?}", v.shape()),
        ));
    }
    if !(1..=32).contains(&window) {
        // (2 w + 1)^2 neighbours a point: beyond 32 no longer local (and 2^63 wrapped round).
        return Err(bad("window", format!("must be 1 to 32, got {window}")));
    }
    let grid: Vec<Vec3> = v.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect();
    let n = py
        .detach(|| {
            with_pool(num_threads, || {
                ppf_core::pointset::normals_organized(&grid, h, w, window, max_distance, viewpoint)
            })
        })?
        .map_err(to_py)?;
    Ok(Array3::from_shape_fn((h, w, 3), |(i, j, k)| n[i * w + j][k]).into_pyarray(py))
}

/// Edge cells of an organized grid: see `ppf_core::pointset::organized_edges`.
#[pyfunction]
#[pyo3(signature = (points, normals, depth, jump, crease_cos, silhouettes, num_threads))]
#[allow(clippy::too_many_arguments)]
fn organized_edges<'py>(
    py: Python<'py>,
    points: PyReadonlyArray3<f32>,
    normals: PyReadonlyArray3<f32>,
    depth: PyReadonlyArray2<f32>,
    jump: f64,
    crease_cos: f64,
    silhouettes: bool,
    num_threads: usize,
) -> PyResult<Bound<'py, PyArray2<bool>>> {
    let (p, n, d) = (points.as_array(), normals.as_array(), depth.as_array());
    let (h, w) = d.dim();
    if p.dim() != (h, w, 3) || n.dim() != (h, w, 3) {
        return Err(bad(
            "points",
            format!(
                "points and normals must be (H, W, 3) over depth's (H, W) = ({h}, {w}), got {:?} and {:?}",
                p.shape(),
                n.shape()
            ),
        ));
    }
    let triples = |a: &numpy::ndarray::ArrayView3<f32>| -> Vec<Vec3> {
        a.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect()
    };
    let (pts, nrm) = (triples(&p), triples(&n));
    let dep: Vec<f32> = d.iter().copied().collect();
    let mask = py
        .detach(|| {
            with_pool(num_threads, || {
                ppf_core::pointset::organized_edges(
                    &pts,
                    &nrm,
                    &dep,
                    h,
                    w,
                    jump,
                    crease_cos,
                    silhouettes,
                )
            })
        })?
        .map_err(to_py)?;
    Ok(Array2::from_shape_vec((h, w), mask)
        .map_err(|e| bad("depth", e))?
        .into_pyarray(py))
}

/// Same-surface Gaussian window average of a depth map (sensor lateral resolution).
#[pyfunction]
#[pyo3(signature = (depth, sigma_px, step, min_support, num_threads))]
fn window_average_depth<'py>(
    py: Python<'py>,
    depth: PyReadonlyArray2<f32>,
    sigma_px: f32,
    step: f32,
    min_support: f32,
    num_threads: usize,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let v = depth.as_array();
    let (h, w) = v.dim();
    let d: Vec<f32> = v.iter().copied().collect();
    let out = py
        .detach(|| {
            with_pool(num_threads, || {
                ppf_core::pointset::window_average_depth(&d, h, w, sigma_px, step, min_support)
            })
        })?
        .map_err(to_py)?;
    Ok(Array2::from_shape_vec((h, w), out)
        .map_err(|e| bad("depth", e))?
        .into_pyarray(py))
}

/// An edge network's output left as depth-to-space blocks, `(block * block, rows, cols)`
/// float32 (plane `dy * block + dx` is the pixel `(dy, dx)` of each cell, ONNX DepthToSpace
/// mode CRD), binarised above `threshold`, cropped to `(height, width)` and, with `thin`,
/// Hilditch-thinned: the bool edge map of [`thin_edges`] in one pass without the
/// full-resolution float map.
#[pyfunction]
#[pyo3(signature = (blocks, block, threshold, height, width, thin, num_threads))]
#[allow(clippy::too_many_arguments)]
fn edges_from_blocks<'py>(
    py: Python<'py>,
    blocks: PyReadonlyArray3<f32>,
    block: usize,
    threshold: f32,
    height: usize,
    width: usize,
    thin: bool,
    num_threads: usize,
) -> PyResult<Bound<'py, PyArray2<bool>>> {
    let v = blocks.as_array();
    // The planes' count against `block` is the core's to check: it sees the values' number.
    let (_, rows, cols) = v.dim();
    let values = c_order(&v);
    let out = py
        .detach(|| {
            with_pool(num_threads, || {
                let map = ppf_core::thinning::blocks_above(
                    &values, block, rows, cols, threshold, height, width,
                )?;
                if thin {
                    ppf_core::thinning::hilditch(&map, width, height)
                } else {
                    Ok(map)
                }
            })
        })?
        .map_err(to_py)?;
    bool_map(py, out, height, width, "blocks")
}

/// 8-bit camera image of a radiance image: Poisson shot noise, Gaussian read noise, gain,
/// rounding; one random stream per row of `seed`.
#[pyfunction]
#[pyo3(signature = (radiance, electrons_per_unit, read_noise_electrons, gain, seed, num_threads))]
fn expose<'py>(
    py: Python<'py>,
    radiance: PyReadonlyArray2<f32>,
    electrons_per_unit: f32,
    read_noise_electrons: f32,
    gain: f32,
    seed: u64,
    num_threads: usize,
) -> PyResult<Bound<'py, PyArray2<u8>>> {
    let v = radiance.as_array();
    let (h, w) = v.dim();
    let r: Vec<f32> = v.iter().copied().collect();
    let exposure = ppf_core::shading::Exposure {
        electrons_per_unit,
        read_noise_electrons,
        gain,
    };
    let out = py
        .detach(|| {
            with_pool(num_threads, || {
                ppf_core::shading::expose(&r, w, &exposure, seed)
            })
        })?
        .map_err(to_py)?;
    Ok(Array2::from_shape_vec((h, w), out)
        .map_err(|e| bad("radiance", e))?
        .into_pyarray(py))
}

/// Normals of unorganized points by kNN PCA.
#[pyfunction]
#[pyo3(signature = (points, k, viewpoint, num_threads))]
fn normals_knn<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<f32>,
    k: usize,
    viewpoint: Option<[f32; 3]>,
    num_threads: usize,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let pts = points_of(&points, "points")?;
    let n = py
        .detach(|| {
            with_pool(num_threads, || {
                ppf_core::pointset::normals_knn(&pts, k, viewpoint)
            })
        })?
        .map_err(to_py)?;
    Ok(vecs_to_array(&n).into_pyarray(py))
}

/// (kept indices, unit tangents).
type TangentsOut<'py> = (Bound<'py, PyArray1<i64>>, Bound<'py, PyArray2<f32>>);
/// (pose 4x4, fitness, inlier_rmse, iterations, converged).
type IcpOut<'py> = (Bound<'py, PyArray2<f64>>, f32, f32, usize, bool);

/// Tangent lines of boundary points: (kept indices, unit tangents).
#[pyfunction]
#[pyo3(signature = (points, k, inlier_distance, min_inlier_fraction, num_threads))]
fn tangents<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<f32>,
    k: usize,
    inlier_distance: f32,
    min_inlier_fraction: f32,
    num_threads: usize,
) -> PyResult<TangentsOut<'py>> {
    let pts = points_of(&points, "points")?;
    let params = ppf_core::pointset::TangentParams {
        k,
        inlier_distance,
        min_inlier_fraction,
    };
    let (idx, t) = py
        .detach(|| with_pool(num_threads, || ppf_core::pointset::tangents(&pts, &params)))?
        .map_err(to_py)?;
    Ok((
        Array1::from_iter(idx.into_iter().map(|i| i as i64)).into_pyarray(py),
        vecs_to_array(&t).into_pyarray(py),
    ))
}

/// ICP of source onto target; returns (pose 4x4, fitness, inlier_rmse, iterations, converged).
#[pyfunction]
#[pyo3(signature = (source, source_directions, target, target_directions, init, kind, method, max_iterations, max_correspondence_distance, mad_factor, max_direction_angle_deg, translation_tolerance, rotation_tolerance_deg, num_threads))]
#[allow(clippy::too_many_arguments)]
fn icp<'py>(
    py: Python<'py>,
    source: PyReadonlyArray2<f32>,
    source_directions: PyReadonlyArray2<f32>,
    target: PyReadonlyArray2<f32>,
    target_directions: PyReadonlyArray2<f32>,
    init: PyReadonlyArray2<f64>,
    kind: &str,
    method: &str,
    max_iterations: usize,
    max_correspondence_distance: f32,
    mad_factor: f32,
    max_direction_angle_deg: f32,
    translation_tolerance: f64,
    rotation_tolerance_deg: f64,
    num_threads: usize,
) -> PyResult<IcpOut<'py>> {
    let src = points_of(&source, "source")?;
    let src_dirs = points_of(&source_directions, "source_directions")?;
    let tgt = points_of(&target, "target")?;
    let tgt_dirs = points_of(&target_directions, "target_directions")?;
    let init = pose_of(&init, "init")?;
    let kind = kind_of(kind)?;
    let method = match method {
        "point_to_point" => IcpMethod::PointToPoint,
        "point_to_plane" => IcpMethod::PointToPlane,
        other => {
            return Err(bad(
                "method",
                format!("expected \"point_to_point\" or \"point_to_plane\", got {other:?}"),
            ))
        }
    };
    let min_cos = if max_direction_angle_deg >= 180.0 {
        -1.0
    } else {
        max_direction_angle_deg.to_radians().cos()
    };
    let params = IcpParams {
        method,
        max_iterations,
        max_correspondence_distance,
        mad_factor,
        min_direction_cos: min_cos,
        translation_tolerance,
        rotation_tolerance: rotation_tolerance_deg.to_radians(),
        patience: 0,
    };
    let r = py
        .detach(|| {
            with_pool(num_threads, || {
                let scene = SceneCloud::new(tgt, &tgt_dirs, kind, "target", "target_directions")?;
                ppf_core::icp(&src, &src_dirs, kind, &scene, &init, &params)
            })
        })?
        .map_err(to_py)?;
    Ok((
        pose_array(&r.pose).into_pyarray(py),
        r.fitness,
        r.inlier_rmse,
        r.iterations,
        r.converged,
    ))
}

/// Hilditch thinning (8-connectivity) of a binary (H, W) image, uint8 (non-zero = foreground)
/// or bool, to one-pixel-wide 8-connected skeletons; returns a bool (H, W) array.
#[pyfunction]
#[pyo3(signature = (image))]
fn thin_edges<'py>(
    py: Python<'py>,
    image: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArray2<bool>>> {
    let arr = image.cast::<PyUntypedArray>().map_err(|_| {
        let found = image
            .get_type()
            .name()
            .map_or_else(|_| "an unknown type".to_string(), |n| n.to_string());
        bad(
            "image",
            format!("expected a numpy array of shape (H, W) and dtype uint8 or bool, got {found}"),
        )
    })?;
    let shape = arr.shape().to_vec();
    if shape.len() != 2 {
        return Err(bad(
            "image",
            format!("expected shape (H, W), got {shape:?}"),
        ));
    }
    if shape.contains(&0) {
        return Err(bad("image", format!("is empty (shape {shape:?})")));
    }
    // A bool array is read through a uint8 view: numpy may hold bytes other than 0 and 1 in a
    // bool array, which would be undefined behaviour as Rust `bool`; non-zero is foreground.
    let dtype = arr.dtype();
    let bytes = if dtype.is_equiv_to(&numpy::dtype::<u8>(py)) {
        image.clone()
    } else if dtype.is_equiv_to(&numpy::dtype::<bool>(py)) {
        image.call_method1("view", (numpy::dtype::<u8>(py),))?
    } else {
        return Err(bad(
            "image",
            format!("expected dtype uint8 or bool, got {dtype}"),
        ));
    };
    let a = bytes
        .cast::<PyArray2<u8>>()
        .map_err(|e| bad("image", e))?
        .try_readonly()
        .map_err(|e| bad("image", e))?;
    let v = a.as_array();
    let (h, w) = v.dim();
    let pixels = c_order(&v);
    let out = py
        .detach(|| guarded(|| ppf_core::thinning::hilditch(&pixels, w, h)))?
        .map_err(to_py)?;
    bool_map(py, out, h, w, "image")
}

/// An array's values in C order: the caller's buffer itself where it is C-contiguous (no
/// copy), else a copy.
fn c_order<'a, T: Copy, D: Dimension>(v: &'a ArrayView<'_, T, D>) -> Cow<'a, [T]> {
    match v.as_slice() {
        Some(s) => Cow::Borrowed(s),
        None => Cow::Owned(v.iter().copied().collect()),
    }
}

/// A `(height, width)` map of 0 / 1 bytes as a numpy bool array.
fn bool_map<'py>(
    py: Python<'py>,
    map: Vec<u8>,
    height: usize,
    width: usize,
    name: &str,
) -> PyResult<Bound<'py, PyArray2<bool>>> {
    Ok(
        Array2::from_shape_vec((height, width), map.into_iter().map(|v| v != 0).collect())
            .map_err(|e| bad(name, e))?
            .into_pyarray(py),
    )
}

/// Triangles tagged with instance ids, for ray casting (rendering, sensors, shadows, piling).
#[pyclass(frozen, module = "ppf_meam._core", name = "RayScene")]
struct PyRayScene {
    inner: Arc<ppf_core::raycast::RayScene>,
}

/// (distance (N,), normal (N, 3), instance (N,), triangle (N,)).
type CastOut<'py> = (
    Bound<'py, PyArray1<f32>>,
    Bound<'py, PyArray2<f32>>,
    Bound<'py, PyArray1<i32>>,
    Bound<'py, PyArray1<i64>>,
);

fn cast_out<'py>(py: Python<'py>, hits: &[ppf_core::raycast::Hit]) -> CastOut<'py> {
    let dist = Array1::from_iter(hits.iter().map(|h| h.distance));
    let normal = Array2::from_shape_fn((hits.len(), 3), |(i, j)| hits[i].normal[j]);
    let inst = Array1::from_iter(hits.iter().map(|h| h.instance));
    let tri = Array1::from_iter(hits.iter().map(|h| {
        if h.instance < 0 {
            -1
        } else {
            h.triangle as i64
        }
    }));
    (
        dist.into_pyarray(py),
        normal.into_pyarray(py),
        inst.into_pyarray(py),
        tri.into_pyarray(py),
    )
}

#[pymethods]
impl PyRayScene {
    #[new]
    #[pyo3(signature = (vertices, triangles, instances, num_threads))]
    fn new(
        py: Python<'_>,
        vertices: PyReadonlyArray2<f32>,
        triangles: PyReadonlyArray2<u32>,
        instances: PyReadonlyArray1<u32>,
        num_threads: usize,
    ) -> PyResult<Self> {
        let v = points_of(&vertices, "vertices")?;
        let t = triangles.as_array();
        if t.ncols() != 3 {
            return Err(bad(
                "triangles",
                format!("expected shape (T, 3), got {:?}", t.shape()),
            ));
        }
        let tris: Vec<[u32; 3]> = t.rows().into_iter().map(|r| [r[0], r[1], r[2]]).collect();
        let inst = instances.as_array().to_vec();
        let scene = py
            .detach(|| {
                with_pool(num_threads, || {
                    ppf_core::raycast::RayScene::new(&v, &tris, inst)
                })
            })?
            .map_err(to_py)?;
        Ok(PyRayScene {
            inner: Arc::new(scene),
        })
    }

    /// First hits of rays; misses have distance inf, instance -1, triangle -1.
    #[pyo3(signature = (origins, directions, max_distance, num_threads))]
    fn cast<'py>(
        &self,
        py: Python<'py>,
        origins: PyReadonlyArray2<f32>,
        directions: PyReadonlyArray2<f32>,
        max_distance: f32,
        num_threads: usize,
    ) -> PyResult<CastOut<'py>> {
        let o = points_of(&origins, "origins")?;
        let d = points_of(&directions, "directions")?;
        let s = self.inner.clone();
        let hits = py
            .detach(|| with_pool(num_threads, || s.cast(&o, &d, max_distance)))?
            .map_err(to_py)?;
        Ok(cast_out(py, &hits))
    }

    /// First hits of rays sharing one origin (a camera's pixel rays): the same answers as
    /// `cast`, found through a z-buffer around the origin (much faster for many rays).
    #[pyo3(signature = (origin, directions, max_distance, num_threads))]
    fn cast_from<'py>(
        &self,
        py: Python<'py>,
        origin: [f32; 3],
        directions: PyReadonlyArray2<f32>,
        max_distance: f32,
        num_threads: usize,
    ) -> PyResult<CastOut<'py>> {
        let d = points_of(&directions, "directions")?;
        let s = self.inner.clone();
        let hits = py
            .detach(|| with_pool(num_threads, || s.cast_from_point(origin, &d, max_distance)))?
            .map_err(to_py)?;
        Ok(cast_out(py, &hits))
    }

    /// Whether anything lies between `eye` and each target point, ignoring the last
    /// `tolerance` before the target (shadow tests towards a light or a second camera).
    #[pyo3(signature = (eye, targets, tolerance, num_threads))]
    fn occluded_from<'py>(
        &self,
        py: Python<'py>,
        eye: [f32; 3],
        targets: PyReadonlyArray2<f32>,
        tolerance: f32,
        num_threads: usize,
    ) -> PyResult<Bound<'py, PyArray1<bool>>> {
        let t = points_of(&targets, "targets")?;
        let s = self.inner.clone();
        let occ = py
            .detach(|| with_pool(num_threads, || s.occluded_from_point(eye, &t, tolerance)))?
            .map_err(to_py)?;
        Ok(Array1::from_vec(occ).into_pyarray(py))
    }

    /// Radiance per unit of light power at the pixels' surface points lit by a point light
    /// (Lambert plus Blinn-Phong, inverse-square fall-off, cast shadows that ignore the last
    /// `own_surface_tolerance` before the point); non-finite points get 0. `materials` rows
    /// are (albedo, specular, shininess), indexed by `material`.
    #[pyo3(signature = (light, reference_distance, irradiance_per_unit, points, normals, view_dirs, material, materials, own_surface_tolerance, num_threads))]
    #[allow(clippy::too_many_arguments)]
    fn point_light_radiance<'py>(
        &self,
        py: Python<'py>,
        light: [f32; 3],
        reference_distance: f32,
        irradiance_per_unit: f32,
        points: PyReadonlyArray2<f32>,
        normals: PyReadonlyArray2<f32>,
        view_dirs: PyReadonlyArray2<f32>,
        material: PyReadonlyArray1<u32>,
        materials: PyReadonlyArray2<f32>,
        own_surface_tolerance: f32,
        num_threads: usize,
    ) -> PyResult<Bound<'py, PyArray1<f32>>> {
        let p = points_of(&points, "points")?;
        let n = points_of(&normals, "normals")?;
        let v = points_of(&view_dirs, "view_dirs")?;
        let m: Vec<u32> = material.as_array().iter().copied().collect();
        let table = materials.as_array();
        if table.ncols() != 3 {
            return Err(bad(
                "materials",
                format!(
                    "expected rows of (albedo, specular, shininess), got shape {:?}",
                    table.shape()
                ),
            ));
        }
        let table: Vec<ppf_core::shading::Material> = table
            .rows()
            .into_iter()
            .map(|r| ppf_core::shading::Material {
                albedo: r[0],
                specular: r[1],
                shininess: r[2],
            })
            .collect();
        let s = self.inner.clone();
        let light = ppf_core::shading::PointLight {
            position: light,
            reference_distance,
            irradiance_per_unit,
        };
        let out = py
            .detach(|| {
                with_pool(num_threads, || {
                    let surface = ppf_core::shading::Surface {
                        points: &p,
                        normals: &n,
                        view_dirs: &v,
                        material: &m,
                        materials: &table,
                    };
                    ppf_core::shading::point_light_radiance(
                        &s,
                        &light,
                        &surface,
                        own_surface_tolerance,
                    )
                })
            })?
            .map_err(to_py)?;
        Ok(Array1::from_vec(out).into_pyarray(py))
    }

    /// Whether each segment (origin, direction, length) meets a triangle.
    #[pyo3(signature = (origins, directions, distances, num_threads))]
    fn occluded<'py>(
        &self,
        py: Python<'py>,
        origins: PyReadonlyArray2<f32>,
        directions: PyReadonlyArray2<f32>,
        distances: PyReadonlyArray1<f32>,
        num_threads: usize,
    ) -> PyResult<Bound<'py, PyArray1<bool>>> {
        let o = points_of(&origins, "origins")?;
        let d = points_of(&directions, "directions")?;
        let m = distances.as_array().to_vec();
        let s = self.inner.clone();
        let occ = py
            .detach(|| with_pool(num_threads, || s.occluded(&o, &d, &m)))?
            .map_err(to_py)?;
        Ok(Array1::from_vec(occ).into_pyarray(py))
    }

    /// Surface crossings of instance `instance` along each ray (odd = inside a closed mesh).
    #[pyo3(signature = (origins, directions, instance, num_threads))]
    fn crossings<'py>(
        &self,
        py: Python<'py>,
        origins: PyReadonlyArray2<f32>,
        directions: PyReadonlyArray2<f32>,
        instance: u32,
        num_threads: usize,
    ) -> PyResult<Bound<'py, PyArray1<u32>>> {
        let o = points_of(&origins, "origins")?;
        let d = points_of(&directions, "directions")?;
        let s = self.inner.clone();
        let c = py
            .detach(|| with_pool(num_threads, || s.crossings(&o, &d, instance)))?
            .map_err(to_py)?;
        Ok(Array1::from_vec(c).into_pyarray(py))
    }

    #[getter]
    fn n_triangles(&self) -> usize {
        self.inner.n_triangles()
    }
}

/// For the tests only: panics on a worker thread of the pool (`worker`) or the calling thread,
/// to show that a panic in the core comes back as InternalError.
#[pyfunction]
#[pyo3(signature = (worker, num_threads=2))]
fn _panic_for_tests(py: Python<'_>, worker: bool, num_threads: usize) -> PyResult<usize> {
    use rayon::prelude::*;
    if worker {
        py.detach(|| {
            with_pool(num_threads, || {
                (0..64usize)
                    .into_par_iter()
                    .map(|i| {
                        if i == 37 {
                            panic!("deliberate panic {i}")
                        } else {
                            i
                        }
                    })
                    .sum()
            })
        })
    } else {
        py.detach(|| guarded(|| -> usize { panic!("deliberate panic on the caller") }))
    }
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyPpfModel>()?;
    m.add_class::<PyRayScene>()?;
    m.add_class::<PySurfaceSamples>()?;
    m.add_class::<PyRefineTargets>()?;
    m.add_function(wrap_pyfunction!(voxel_downsample, m)?)?;
    m.add_function(wrap_pyfunction!(normals_organized, m)?)?;
    m.add_function(wrap_pyfunction!(organized_edges, m)?)?;
    m.add_function(wrap_pyfunction!(normals_knn, m)?)?;
    m.add_function(wrap_pyfunction!(window_average_depth, m)?)?;
    m.add_function(wrap_pyfunction!(tangents, m)?)?;
    m.add_function(wrap_pyfunction!(icp, m)?)?;
    m.add_function(wrap_pyfunction!(thin_edges, m)?)?;
    m.add_function(wrap_pyfunction!(edges_from_blocks, m)?)?;
    m.add_function(wrap_pyfunction!(expose, m)?)?;
    m.add("InvalidInputError", m.py().get_type::<InvalidInputError>())?;
    m.add("ModelFileError", m.py().get_type::<ModelFileError>())?;
    m.add("InternalError", m.py().get_type::<InternalError>())?;
    m.add_function(wrap_pyfunction!(_panic_for_tests, m)?)?;
    m.add("MODEL_FORMAT_VERSION", ppf_core::model_file::FORMAT_VERSION)?;
    Ok(())
}

//! The `semapp` Python package: semapp-core's scenes, import, ground truth,
//! prediction, baselines and metrics on NumPy arrays. Grids go out as
//! arrays that own the Rust buffer (no copy on the way out); arrays come in
//! in any float dtype and layout (converted once, as the library needs
//! owned grids). Every library error is a `semapp.SemappError` carrying the
//! library's message.

use std::collections::HashMap;
use std::path::PathBuf;

use numpy::ndarray::{Array2, Array3};
use numpy::{AllowTypeChange, IntoPyArray, PyArray2, PyArray3, PyArrayLike2, PyArrayLike3};
use pyo3::create_exception;
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use pyo3::types::PyDict;

use semapp_core::baselines::{
    uniform_walkable_prior, ClassPrior, LogLinear, LogLinearConfig, RouteConfig,
};
use semapp_core::crops::{sliding_windows, Symmetry};
use semapp_core::dataset::{write_scene, Provenance, Scene, SceneMeta, Target};
use semapp_core::grid::{Grid, Layers};
use semapp_core::import::{import_map as core_import_map, ImportOptions, MapSource, TrackSource};
use semapp_core::metrics::{self, GroundDistance, PAPER_EPS};
use semapp_core::models::Device;
use semapp_core::predict::{Predictor as CorePredictor, Stitching};
use semapp_core::priors::{build_priors, GridSpec, PriorOptions};
use semapp_core::semantics::ClassSet;
use semapp_core::tracks::{Sample, Track, TrackSet};

create_exception!(
    semapp,
    SemappError,
    PyException,
    "An input semapp cannot use; the message names the file, line or cell."
);

fn err(e: impl std::fmt::Display) -> PyErr {
    SemappError::new_err(e.to_string())
}

fn grid_out<'py>(py: Python<'py>, g: &Grid) -> PyResult<Bound<'py, PyArray2<f32>>> {
    Array2::from_shape_vec((g.height(), g.width()), g.data().to_vec())
        .map(|a| a.into_pyarray(py))
        .map_err(err)
}

fn grid_in(a: &PyArrayLike2<'_, f32, AllowTypeChange>, what: &str) -> PyResult<Grid> {
    let v = a.as_array();
    let (h, w) = v.dim();
    Grid::from_vec(w, h, v.iter().copied().collect())
        .ok_or_else(|| err(format!("{what}: an empty or ragged [H, W] array")))
}

fn target(name: &str) -> PyResult<Target> {
    name.parse::<Target>().map_err(err)
}

/// A scene: its semantic map and, when it has them, its ground-truth grids.
#[pyclass(name = "Scene", module = "semapp", frozen)]
struct PyScene {
    inner: Scene,
}

impl PyScene {
    fn ground_truth<'py>(
        &self,
        py: Python<'py>,
        t: Target,
    ) -> PyResult<Option<Bound<'py, PyArray2<f32>>>> {
        self.inner.target(t).map(|g| grid_out(py, g)).transpose()
    }
}

#[pymethods]
impl PyScene {
    #[getter]
    fn name(&self) -> &str {
        &self.inner.meta.name
    }
    /// Metres per cell.
    #[getter]
    fn cell_m(&self) -> f64 {
        self.inner.meta.cell_m
    }
    #[getter]
    fn width(&self) -> usize {
        self.inner.meta.width
    }
    #[getter]
    fn height(&self) -> usize {
        self.inner.meta.height
    }
    /// The semantic channels' names, in the order of `semantics`.
    #[getter]
    fn classes(&self) -> Vec<String> {
        self.inner
            .meta
            .class_set
            .channels
            .iter()
            .map(|c| c.name.clone())
            .collect()
    }
    /// `[classes, H, W]` float32: each class's fraction of each cell.
    #[getter]
    fn semantics<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray3<f32>>> {
        let s = &self.inner.semantics;
        Array3::from_shape_vec((s.channels(), s.height(), s.width()), s.data().to_vec())
            .map(|a| a.into_pyarray(py))
            .map_err(err)
    }
    /// Ground truth `[H, W]`: where people walk (sums to 1), or None.
    #[getter]
    fn occupancy<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyArray2<f32>>>> {
        self.ground_truth(py, Target::Occupancy)
    }
    /// Where people stay (seconds per cell, sums to 1), or None.
    #[getter]
    fn dwell<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyArray2<f32>>>> {
        self.ground_truth(py, Target::Dwell)
    }
    /// Where people stop (sums to 1), or None.
    #[getter]
    fn stops<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyArray2<f32>>>> {
        self.ground_truth(py, Target::Stops)
    }
    /// Mean walking speed in m/s (0 where nobody passed), or None.
    #[getter]
    fn speed<'py>(&self, py: Python<'py>) -> PyResult<Option<Bound<'py, PyArray2<f32>>>> {
        self.ground_truth(py, Target::Speed)
    }
    /// Writes the scene into the dataset directory `dataset` (refuses to
    /// replace a scene of the same name unless `overwrite`).
    #[pyo3(signature = (dataset, overwrite = false))]
    fn write(&self, dataset: PathBuf, overwrite: bool) -> PyResult<()> {
        write_scene(&dataset, &self.inner, overwrite).map_err(err)
    }
    fn __repr__(&self) -> String {
        let m = &self.inner.meta;
        format!(
            "Scene({:?}, {}x{} cells of {} m, {} classes, ground truth: {})",
            m.name,
            m.width,
            m.height,
            m.cell_m,
            m.class_set.len(),
            self.inner.has_ground_truth()
        )
    }
}

/// Reads a scene directory (one of a dataset's, as `semapp import` writes them).
#[pyfunction]
fn read_scene(path: PathBuf) -> PyResult<PyScene> {
    Ok(PyScene {
        inner: Scene::read(&path).map_err(err)?,
    })
}

/// A scene from a semantics array `[classes, H, W]` (fractions per cell) of
/// the class set `classes` (sdd13, sdd9, ynet5 or a labelmap.txt path).
#[pyfunction]
#[pyo3(signature = (semantics, cell_m, classes = "sdd13", name = "scene"))]
fn scene_from_arrays(
    semantics: PyArrayLike3<'_, f32, AllowTypeChange>,
    cell_m: f64,
    classes: &str,
    name: &str,
) -> PyResult<PyScene> {
    let set = ClassSet::resolve(classes).map_err(err)?;
    let v = semantics.as_array();
    let (c, h, w) = v.dim();
    if c != set.len() {
        return Err(err(format!(
            "semantics has {c} channels, the class set {} has {}",
            set.name,
            set.len()
        )));
    }
    if !(cell_m.is_finite() && cell_m > 0.0) {
        return Err(err(format!("cell size {cell_m} m: must be positive")));
    }
    let layers = Layers::from_vec(c, w, h, v.iter().copied().collect())
        .ok_or_else(|| err("semantics: an empty array"))?;
    let scene = Scene {
        meta: SceneMeta {
            name: name.to_owned(),
            cell_m,
            width: w,
            height: h,
            track_count: None,
            class_set: set,
            provenance: Provenance {
                source: "python".into(),
                ..Provenance::default()
            },
        },
        semantics: layers,
        occupancy: None,
        dwell: None,
        stops: None,
        speed: None,
        reference: None,
    };
    scene.validate().map_err(err)?;
    Ok(PyScene { inner: scene })
}

/// Imports one map image (colour or index PNG of `classes`), with ground
/// truth when `tracks` (CSV `track_id,t_s,x_m,y_m`) is given.
#[pyfunction]
#[pyo3(signature = (map, metres_per_pixel, name, classes = "sdd13", tracks = None, shades = None, cell_m = 0.4))]
fn import_map(
    map: PathBuf,
    metres_per_pixel: f64,
    name: String,
    classes: &str,
    tracks: Option<PathBuf>,
    shades: Option<PathBuf>,
    cell_m: f64,
) -> PyResult<PyScene> {
    let src = MapSource {
        name,
        map,
        class_set: ClassSet::resolve(classes).map_err(err)?,
        metres_per_pixel,
        shades,
        tracks: tracks.map(TrackSource::Csv),
        reference: None,
    };
    let opts = ImportOptions {
        cell_m,
        ..ImportOptions::default()
    };
    Ok(PyScene {
        inner: core_import_map(&src, &opts).map_err(err)?,
    })
}

/// The ground-truth grids of trajectories `tracks` (`[N, 4]`: track id,
/// seconds, x and y in metres from the map's top-left corner) on a grid of
/// `width x height` cells of `cell_m` metres: a dict of occupancy, dwell,
/// stops (distributions), speed (m/s) and track_count.
#[pyfunction]
fn ground_truth<'py>(
    py: Python<'py>,
    tracks: PyArrayLike2<'py, f64, AllowTypeChange>,
    width: usize,
    height: usize,
    cell_m: f64,
) -> PyResult<Bound<'py, PyDict>> {
    let v = tracks.as_array();
    if v.ncols() != 4 {
        return Err(err(format!(
            "tracks: expected [N, 4] (track id, t_s, x_m, y_m), got [{}, {}]",
            v.nrows(),
            v.ncols()
        )));
    }
    if width == 0 || height == 0 || !(cell_m.is_finite() && cell_m > 0.0) {
        return Err(err(
            "width and height must be at least 1 cell, cell_m positive",
        ));
    }
    let mut rows: HashMap<u64, Track> = HashMap::new();
    for (i, row) in v.rows().into_iter().enumerate() {
        if row.iter().any(|x| !x.is_finite()) || row[0] < 0.0 || row[0].fract() != 0.0 {
            return Err(err(format!(
                "tracks row {i}: {:?} (ids must be integers >= 0, everything finite)",
                row.to_vec()
            )));
        }
        let id = row[0] as u64;
        rows.entry(id)
            .or_insert_with(|| Track {
                id,
                label: "Pedestrian".into(),
                samples: Vec::new(),
            })
            .samples
            .push(Sample {
                t: row[1],
                x: row[2],
                y: row[3],
            });
    }
    // As a track CSV is read: tracks by id, samples by time.
    let tracks = TrackSet::from_rows(rows);
    let spec = GridSpec {
        width,
        height,
        cell_m,
    };
    let priors = build_priors(&tracks, &spec, &PriorOptions::default());
    let out = PyDict::new(py);
    out.set_item("occupancy", grid_out(py, &priors.occupancy)?)?;
    out.set_item("dwell", grid_out(py, &priors.dwell)?)?;
    out.set_item("stops", grid_out(py, &priors.stops)?)?;
    out.set_item("speed", grid_out(py, &priors.speed)?)?;
    out.set_item("track_count", priors.track_count)?;
    Ok(out)
}

/// A trained run (a directory made by `semapp train`, `semapp eval
/// crossval` or `semapp weights import`), ready to predict whole maps.
#[pyclass(name = "Predictor", module = "semapp", unsendable)]
struct PyPredictor {
    // Boxed: the network's tensors ask for more alignment than a Python
    // object's storage gives.
    inner: Box<CorePredictor>,
}

#[pymethods]
impl PyPredictor {
    /// `tta`: also predict every window under the 8 symmetries of the
    /// square and average; `taper`: weight overlapping windows towards
    /// their centres; `last`: the last epoch's weights instead of the best.
    #[new]
    #[pyo3(signature = (run, tta = false, taper = false, last = false))]
    fn new(run: PathBuf, tta: bool, taper: bool, last: bool) -> PyResult<Self> {
        let p = CorePredictor::load(&run, last, Device::flex()).map_err(err)?;
        let symmetries = if tta {
            Symmetry::ALL.to_vec()
        } else {
            Vec::new()
        };
        Ok(Self {
            inner: Box::new(p.with_stitching(Stitching { symmetries, taper })),
        })
    }
    /// The targets it predicts, in order.
    #[getter]
    fn targets(&self) -> Vec<String> {
        self.inner
            .spec
            .targets
            .iter()
            .map(|t| t.to_string())
            .collect()
    }
    /// Whole-map prediction of `scene` (sliding windows `stride` cells apart,
    /// default a quarter of the crop): a dict target -> `[H, W]` array
    /// (distributions sum to 1, speed in m/s).
    #[pyo3(signature = (scene, stride = None, batch = 32))]
    fn predict<'py>(
        &self,
        py: Python<'py>,
        scene: &PyScene,
        stride: Option<usize>,
        batch: usize,
    ) -> PyResult<Bound<'py, PyDict>> {
        let s = &scene.inner;
        if s.semantics.channels() != self.inner.spec.in_channels() {
            return Err(err(format!(
                "scene {} has {} semantic channels, the model was trained on {}",
                s.meta.name,
                s.semantics.channels(),
                self.inner.spec.in_channels()
            )));
        }
        let size = self.inner.crop_size;
        let stride = stride.unwrap_or((size / 4).max(1));
        let windows = sliding_windows(
            s.meta.width.max(size),
            s.meta.height.max(size),
            size,
            stride,
        )
        .map_err(err)?;
        let (grids, _) = self
            .inner
            .predict_scene(s, &windows, batch.max(1))
            .map_err(err)?;
        let out = PyDict::new(py);
        for (g, t) in grids.iter().zip(&self.inner.spec.targets) {
            out.set_item(t.to_string(), grid_out(py, g)?)?;
        }
        Ok(out)
    }
}

fn refs<'a>(train: &'a [PyRef<'a, PyScene>]) -> Vec<&'a Scene> {
    train.iter().map(|s| &s.inner).collect()
}

/// The uniform prior over the scene's walkable cells.
#[pyfunction]
fn uniform<'py>(py: Python<'py>, scene: &PyScene) -> PyResult<Bound<'py, PyArray2<f32>>> {
    grid_out(py, &uniform_walkable_prior(&scene.inner).map_err(err)?)
}

/// The class prior fitted on `train` (each class's mean density), spread by
/// `test`'s class fractions.
#[pyfunction]
#[pyo3(signature = (train, test, target = "occupancy"))]
fn class_prior<'py>(
    py: Python<'py>,
    train: Vec<PyRef<'py, PyScene>>,
    test: &PyScene,
    target: &str,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let fitted = ClassPrior::fit(&refs(&train), self::target(target)?).map_err(err)?;
    grid_out(py, &fitted.predict(&test.inner).map_err(err)?)
}

/// The log-linear model of multi-scale class context fitted on `train`
/// (maximum likelihood, semapp's default features and penalty), for `test`;
/// `routes=True` adds the route-flow feature (where the cheapest routes
/// between the map's border and its entrances run).
#[pyfunction]
#[pyo3(signature = (train, test, target = "occupancy", routes = false))]
fn log_linear<'py>(
    py: Python<'py>,
    train: Vec<PyRef<'py, PyScene>>,
    test: &PyScene,
    target: &str,
    routes: bool,
) -> PyResult<Bound<'py, PyArray2<f32>>> {
    let config = LogLinearConfig {
        routes: routes.then(RouteConfig::default),
        ..LogLinearConfig::default()
    };
    let fitted = LogLinear::fit(&refs(&train), self::target(target)?, &config).map_err(err)?;
    grid_out(py, &fitted.predict(&test.inner).map_err(err)?)
}

/// Two grids of one shape, and their (width, height).
fn pair(
    p: &PyArrayLike2<'_, f32, AllowTypeChange>,
    q: &PyArrayLike2<'_, f32, AllowTypeChange>,
) -> PyResult<(Grid, Grid, usize, usize)> {
    let (p, q) = (grid_in(p, "p")?, grid_in(q, "q")?);
    let (w, h) = metrics::same_shape(&p, &q).map_err(err)?;
    Ok((p, q, w, h))
}

/// KL(P || Q) in nats (both normalised to sum 1; the paper's epsilon).
#[pyfunction]
fn kl(
    p: PyArrayLike2<'_, f32, AllowTypeChange>,
    q: PyArrayLike2<'_, f32, AllowTypeChange>,
) -> PyResult<f64> {
    let (p, q, w, h) = pair(&p, &q)?;
    metrics::kl_divergence(p.data(), q.data(), w, h, PAPER_EPS).map_err(err)
}

/// KL(Q || P) in nats.
#[pyfunction]
fn reverse_kl(
    p: PyArrayLike2<'_, f32, AllowTypeChange>,
    q: PyArrayLike2<'_, f32, AllowTypeChange>,
) -> PyResult<f64> {
    let (p, q, w, h) = pair(&p, &q)?;
    metrics::reverse_kl(p.data(), q.data(), w, h, PAPER_EPS).map_err(err)
}

/// The paper's EMD between 8-bit value histograms (it ignores where mass is).
#[pyfunction]
fn paper_emd(
    p: PyArrayLike2<'_, f32, AllowTypeChange>,
    q: PyArrayLike2<'_, f32, AllowTypeChange>,
) -> PyResult<f64> {
    let (p, q, w, h) = pair(&p, &q)?;
    metrics::paper_emd(p.data(), q.data(), w, h).map_err(err)
}

fn ground(name: &str) -> PyResult<GroundDistance> {
    match name {
        "manhattan" => Ok(GroundDistance::Manhattan),
        "euclidean" => Ok(GroundDistance::Euclidean),
        other => Err(err(format!(
            "ground distance {other:?}: use \"manhattan\" (exact) or \"euclidean\""
        ))),
    }
}

/// The earth mover's distance in metres between the two grids'
/// distributions on cells of `cell_m` metres.
#[pyfunction]
#[pyo3(signature = (p, q, cell_m, ground = "manhattan"))]
fn spatial_emd(
    p: PyArrayLike2<'_, f32, AllowTypeChange>,
    q: PyArrayLike2<'_, f32, AllowTypeChange>,
    cell_m: f64,
    ground: &str,
) -> PyResult<f64> {
    let (p, q, w, h) = pair(&p, &q)?;
    let g = self::ground(ground)?;
    Ok(metrics::spatial_emd(p.data(), q.data(), w, h, cell_m, g)
        .map_err(err)?
        .metres)
}

/// Every metric of `semapp score`: a dict with kl, reverse_kl, paper_emd,
/// spatial_emd_m, spatial_emd_method, spatial_emd_exact, spatial_emd_bound_m
/// (the exact EMD is within that many metres: 0 unless the map was coarsened).
#[pyfunction]
#[pyo3(signature = (truth, prediction, cell_m, ground = "manhattan"))]
fn score<'py>(
    py: Python<'py>,
    truth: PyArrayLike2<'py, f32, AllowTypeChange>,
    prediction: PyArrayLike2<'py, f32, AllowTypeChange>,
    cell_m: f64,
    ground: &str,
) -> PyResult<Bound<'py, PyDict>> {
    let (p, q, _, _) = pair(&truth, &prediction)?;
    let s = metrics::score(&p, &q, cell_m, self::ground(ground)?).map_err(err)?;
    let out = PyDict::new(py);
    out.set_item("kl", s.kl)?;
    out.set_item("reverse_kl", s.reverse_kl)?;
    out.set_item("paper_emd", s.paper_emd)?;
    out.set_item("spatial_emd_m", s.spatial_emd.metres)?;
    out.set_item("spatial_emd_method", s.spatial_emd.method.to_string())?;
    out.set_item("spatial_emd_exact", s.spatial_emd.method.is_exact())?;
    out.set_item("spatial_emd_bound_m", s.spatial_emd.bound_m)?;
    Ok(out)
}

#[pymodule]
fn _semapp(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("SemappError", m.py().get_type::<SemappError>())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_class::<PyScene>()?;
    m.add_class::<PyPredictor>()?;
    m.add_function(wrap_pyfunction!(read_scene, m)?)?;
    m.add_function(wrap_pyfunction!(scene_from_arrays, m)?)?;
    m.add_function(wrap_pyfunction!(import_map, m)?)?;
    m.add_function(wrap_pyfunction!(ground_truth, m)?)?;
    m.add_function(wrap_pyfunction!(uniform, m)?)?;
    m.add_function(wrap_pyfunction!(class_prior, m)?)?;
    m.add_function(wrap_pyfunction!(log_linear, m)?)?;
    m.add_function(wrap_pyfunction!(kl, m)?)?;
    m.add_function(wrap_pyfunction!(reverse_kl, m)?)?;
    m.add_function(wrap_pyfunction!(paper_emd, m)?)?;
    m.add_function(wrap_pyfunction!(spatial_emd, m)?)?;
    m.add_function(wrap_pyfunction!(score, m)?)?;
    Ok(())
}

//! `import cylindtrack`: the tracker (crates/cylindtrack-core) and the
//! evaluator (crates/cylindtrack-eval) for Python, without a server.
//!
//! Detections come in as one numpy array a frame and tracks go out as
//! arrays, built only when read: no Python object per detection or track.
//! Every refusal is a `ValueError` carrying the tracker's own message (the
//! words the service answers with), and no Rust panic reaches Python as
//! anything but a `RuntimeError`.

use cylindtrack_core::geometry::{BBox, ErpFrame};
use cylindtrack_core::map::{CameraInMap, Mounting, Pose};
use cylindtrack_core::tracker::{
    Detection, MAX_FRAME_INDEX, Preset, SettingValues, StepOutput, Tracker as CoreTracker, TrackerConfig, settings,
};
use cylindtrack_eval::mot::{RawSequence, parse_gt, parse_tracks, read_tree};
use cylindtrack_eval::{BcicParams, EvalOptions, Preproc, Similarity, bcic, combine, evaluate_raw, report_json};
use numpy::ndarray::{Array2, ArrayView2};
use numpy::{IntoPyArray, PyArray1, PyArray2, PyReadonlyArray2};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList, PyString};
use std::fmt::Display;
use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// From this many detections on, a step lets other Python threads run
/// while it works; below, handing the interpreter over and back costs more
/// than the step.
const RELEASE_THE_GIL_FROM: usize = 128;

/// The columns of [`Frame::states`]: the cylindrical Kalman state.
const STATE_COLUMNS: [&str; 8] = [
    "theta",
    "y_center",
    "aspect",
    "height",
    "theta_velocity",
    "y_center_velocity",
    "aspect_velocity",
    "height_velocity",
];

fn value_error(e: impl Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// Runs `f`, turning a panic into a `RuntimeError` that says it is a bug;
/// without this, PyO3 raises `PanicException`, which derives from
/// `BaseException` and so escapes `except Exception`.
fn guarded<T>(f: impl FnOnce() -> PyResult<T>) -> PyResult<T> {
    catch_unwind(AssertUnwindSafe(f)).unwrap_or_else(|payload| {
        let reason = payload
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "no message".into());
        Err(PyRuntimeError::new_err(format!("internal error in cylindtrack (a bug, please report it): {reason}")))
    })
}

/// A 2-D float array from whatever the caller passed: float64 and float32
/// arrays as they are, anything else through `numpy.asarray`.
fn float_rows(py: Python<'_>, value: &Bound<'_, PyAny>, field: &str) -> PyResult<Array2<f64>> {
    if let Ok(a) = value.extract::<PyReadonlyArray2<'_, f64>>() {
        return Ok(a.as_array().to_owned());
    }
    if let Ok(a) = value.extract::<PyReadonlyArray2<'_, f32>>() {
        return Ok(a.as_array().mapv(f64::from));
    }
    let numpy = py.import("numpy")?;
    let converted = numpy
        .call_method1("asarray", (value, "float64"))
        .map_err(|e| value_error(format!("invalid {field}: not an array of numbers ({e})")))?;
    let shape: Vec<usize> = converted.getattr("shape")?.extract()?;
    // No rows at all: `[]` (shape (0,)) or (0, k).
    match shape.as_slice() {
        [0] => return Ok(Array2::zeros((0, 0))),
        [0, columns] => return Ok(Array2::zeros((0, *columns))),
        _ => {}
    }
    let a = converted
        .extract::<PyReadonlyArray2<'_, f64>>()
        .map_err(|_| value_error(format!("invalid {field}: must be a 2-D array, got shape {shape:?}")))?;
    Ok(a.as_array().to_owned())
}

/// `(N, 5|6|7)` rows of `x, y, w, h, score[, depth[, class]]`; NaN depth
/// or class is none. The tracker checks each box, score and depth itself.
fn detections_of<T: Copy + Into<f64>>(rows: ArrayView2<'_, T>) -> PyResult<Vec<Detection>> {
    let columns = rows.ncols();
    if rows.nrows() > 0 && !(5..=7).contains(&columns) {
        return Err(value_error(format!(
            "invalid detections: must have 5, 6 or 7 columns (x, y, w, h, score[, depth[, class]]), got shape ({}, {columns})",
            rows.nrows()
        )));
    }
    rows.outer_iter()
        .enumerate()
        .map(|(i, r)| {
            let v = |k: usize| -> f64 { r[k].into() };
            let mut d = Detection::new(BBox::new(v(0), v(1), v(2), v(3)), v(4));
            if columns >= 6 && !v(5).is_nan() {
                d.depth = Some(v(5));
            }
            if columns == 7 && !v(6).is_nan() {
                let class = v(6);
                if !(class.is_finite() && class.fract() == 0.0 && class.abs() < 2f64.powi(53)) {
                    return Err(value_error(format!(
                        "invalid detections[{i}].class: must be a whole number or NaN, got {class}"
                    )));
                }
                d.class = Some(class as i64);
            }
            Ok(d)
        })
        .collect()
}

/// Three numbers given as a dict with exactly `keys` (absent ones
/// `default`, or refused when there is none) or as any sequence of three in
/// the order of `keys` (a tuple, a list, a numpy array).
fn three_numbers(value: &Bound<'_, PyAny>, field: &str, keys: [&str; 3], default: Option<f64>) -> PyResult<[f64; 3]> {
    let number = |v: &Bound<'_, PyAny>, key: &str| -> PyResult<f64> {
        v.extract::<f64>().map_err(|_| value_error(format!("invalid {field}.{key}: must be a number")))
    };
    if let Ok(d) = value.cast::<PyDict>() {
        for k in d.keys() {
            let name: String = k.extract().unwrap_or_else(|_| "?".into());
            if !keys.contains(&name.as_str()) {
                return Err(value_error(format!(
                    "invalid {field}: unknown key {name:?}; it takes {}",
                    keys.join(", ")
                )));
            }
        }
        let mut out = [0.0; 3];
        for (slot, key) in out.iter_mut().zip(keys) {
            *slot = match (d.get_item(key)?, default) {
                (Some(v), _) => number(&v, key)?,
                (None, Some(fallback)) => fallback,
                (None, None) => return Err(value_error(format!("invalid {field}: has no {key:?}"))),
            };
        }
        return Ok(out);
    }
    let items: Vec<Bound<'_, PyAny>> = value
        .try_iter()
        .and_then(|it| it.collect::<PyResult<Vec<_>>>())
        .map_err(|_| value_error(format!("invalid {field}: must be ({}) or a dict", keys.join(", "))))?;
    if items.len() != 3 {
        return Err(value_error(format!(
            "invalid {field}: must be ({}) or a dict, got {} values",
            keys.join(", "),
            items.len()
        )));
    }
    Ok([number(&items[0], keys[0])?, number(&items[1], keys[1])?, number(&items[2], keys[2])?])
}

/// A pose as `(x, y, yaw)` or a dict with those keys.
fn pose_of(value: &Bound<'_, PyAny>) -> PyResult<Pose> {
    let [x, y, yaw] = three_numbers(value, "pose", ["x", "y", "yaw"], None)?;
    let pose = Pose { x, y, yaw };
    pose.validate("pose").map_err(value_error)?;
    Ok(pose)
}

/// A mounting as `(yaw, x, y)` or a dict with those keys (each absent one
/// 0), as the service's `mounting` takes it.
fn mounting_of(value: &Bound<'_, PyAny>) -> PyResult<Mounting> {
    let [yaw, x, y] = three_numbers(value, "mounting", ["yaw", "x", "y"], Some(0.0))?;
    let mounting = Mounting { yaw, x, y };
    mounting.validate("mounting").map_err(value_error)?;
    Ok(mounting)
}

/// A Python value as JSON, for settings and state dicts.
fn json_of(value: &Bound<'_, PyAny>, field: &str) -> PyResult<serde_json::Value> {
    use serde_json::Value;
    if value.is_none() {
        return Ok(Value::Null);
    }
    if let Ok(b) = value.extract::<bool>() {
        return Ok(Value::Bool(b));
    }
    if let Ok(i) = value.extract::<u64>() {
        return Ok(Value::from(i));
    }
    if let Ok(i) = value.extract::<i64>() {
        return Ok(Value::from(i));
    }
    if let Ok(f) = value.extract::<f64>() {
        return serde_json::Number::from_f64(f)
            .map(Value::Number)
            .ok_or_else(|| value_error(format!("invalid {field}: must be a finite number, got {f}")));
    }
    if value.is_instance_of::<PyString>() {
        return Ok(Value::String(value.extract::<String>()?));
    }
    if let Ok(d) = value.cast::<PyDict>() {
        let mut map = serde_json::Map::new();
        for (k, v) in d.iter() {
            let key: String = k.extract().map_err(|_| value_error(format!("invalid {field}: keys must be strings")))?;
            let inner = json_of(&v, &format!("{field}.{key}"))?;
            map.insert(key, inner);
        }
        return Ok(Value::Object(map));
    }
    if let Ok(items) = value.try_iter() {
        let mut list = Vec::new();
        for (i, item) in items.enumerate() {
            list.push(json_of(&item?, &format!("{field}[{i}]"))?);
        }
        return Ok(Value::Array(list));
    }
    Err(value_error(format!("invalid {field}: {} is not a JSON value", value.get_type().name()?)))
}

/// JSON as Python values (objects become dicts, numbers int or float).
fn py_of<'py>(py: Python<'py>, value: &serde_json::Value) -> PyResult<Bound<'py, PyAny>> {
    use serde_json::Value;
    Ok(match value {
        Value::Null => py.None().into_bound(py),
        Value::Bool(b) => b.into_pyobject(py)?.to_owned().into_any(),
        Value::Number(n) => match (n.as_u64(), n.as_i64()) {
            (Some(u), _) => u.into_pyobject(py)?.into_any(),
            (None, Some(i)) => i.into_pyobject(py)?.into_any(),
            _ => n.as_f64().unwrap_or(f64::NAN).into_pyobject(py)?.into_any(),
        },
        Value::String(s) => s.into_pyobject(py)?.into_any(),
        Value::Array(items) => {
            let list = PyList::empty(py);
            for item in items {
                list.append(py_of(py, item)?)?;
            }
            list.into_any()
        }
        Value::Object(map) => {
            let dict = PyDict::new(py);
            for (k, v) in map {
                dict.set_item(k, py_of(py, v)?)?;
            }
            dict.into_any()
        }
    })
}

/// The config a preset (or ablation row) names, with `settings` over it.
fn config_of(preset: &str, settings: Option<&Bound<'_, PyDict>>) -> PyResult<TrackerConfig> {
    let config = TrackerConfig::named(preset).map_err(value_error)?;
    let Some(settings) = settings else { return Ok(config) };
    let mut overrides = Vec::with_capacity(settings.len());
    for (key, value) in settings.iter() {
        let key: String = key.extract()?;
        let raw = match json_of(&value, &key)? {
            serde_json::Value::String(word) => word,
            other => other.to_string(),
        };
        overrides.push(format!("{key}={raw}"));
    }
    config.with_overrides(overrides.iter().map(String::as_str)).map_err(value_error)
}

/// One stream's tracker: `Tracker(width, height, fps=30.0, preset="gated",
/// mounting=None, **settings)`.
#[pyclass(module = "cylindtrack._native", name = "Tracker")]
struct PyTracker {
    tracker: CoreTracker,
    preset: String,
    mounting: Option<Mounting>,
    /// The camera in the map at the last frame that came with a pose.
    camera: Option<CameraInMap>,
    /// Set when a step panicked: the state may be half updated.
    broken: bool,
}

impl PyTracker {
    fn usable(&self) -> PyResult<()> {
        if self.broken {
            return Err(PyRuntimeError::new_err(
                "this tracker stopped at an internal error; restore it from a state_dict taken before",
            ));
        }
        Ok(())
    }

    fn state_json(&self) -> serde_json::Value {
        serde_json::json!({
            "format": 1,
            "preset": self.preset,
            "tracker": serde_json::to_value(&self.tracker).expect("a tracker serializes"),
            "camera": self.camera.map(|c| serde_json::to_value(c).expect("a camera serializes")),
            "mounting": self.mounting.map(|m| serde_json::to_value(m).expect("a mounting serializes")),
        })
    }
}

#[pymethods]
impl PyTracker {
    #[new]
    #[pyo3(signature = (width, height, fps = 30.0, preset = "gated", mounting = None, **settings))]
    fn new(
        width: f64,
        height: f64,
        fps: f64,
        preset: &str,
        mounting: Option<&Bound<'_, PyAny>>,
        settings: Option<&Bound<'_, PyDict>>,
    ) -> PyResult<Self> {
        guarded(|| {
            let frame = ErpFrame::new(width, height).map_err(value_error)?;
            let config = config_of(preset, settings)?;
            let tracker = CoreTracker::new(config, frame, fps).map_err(value_error)?;
            let mounting = mounting.filter(|m| !m.is_none()).map(mounting_of).transpose()?;
            Ok(Self { tracker, preset: preset.to_string(), mounting, camera: None, broken: false })
        })
    }

    /// Tracks one frame. `detections`: `(N, 5|6|7)` rows of `x, y, w, h,
    /// score[, depth[, class]]` (float32 or float64; NaN depth or class:
    /// none). `frame`: its index, default the last plus one (1 first).
    /// `ego_yaw`: the camera's turn since the last frame, radians; without
    /// it, the turn between this pose and the last frame's. `pose`: the
    /// robot's `(x, y, yaw)` in the map, which places the tracks on it.
    #[pyo3(signature = (detections, ego_yaw = None, pose = None, frame = None))]
    fn step(
        &mut self,
        py: Python<'_>,
        detections: &Bound<'_, PyAny>,
        ego_yaw: Option<f64>,
        pose: Option<&Bound<'_, PyAny>>,
        frame: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Frame> {
        self.usable()?;
        guarded(|| {
            // float64 and float32 arrays are read where they are; anything
            // else goes through numpy.asarray first.
            let detections = if detections.is_none() {
                Vec::new()
            } else if let Ok(a) = detections.extract::<PyReadonlyArray2<'_, f64>>() {
                detections_of(a.as_array())?
            } else if let Ok(a) = detections.extract::<PyReadonlyArray2<'_, f32>>() {
                detections_of(a.as_array())?
            } else {
                detections_of(float_rows(py, detections, "detections")?.view())?
            };
            let index = match frame {
                Some(f) if !f.is_none() => match f.extract::<u64>() {
                    Ok(v) if v <= MAX_FRAME_INDEX => v,
                    _ => {
                        let shown = f.repr().map_or_else(|_| "?".to_string(), |r| r.to_string());
                        return Err(value_error(format!(
                            "invalid frame: must be a whole number in [0, {MAX_FRAME_INDEX}], got {shown}"
                        )));
                    }
                },
                _ => self.tracker.last_frame().map_or(1, |last| last.saturating_add(1)),
            };
            let pose = pose.filter(|p| !p.is_none()).map(pose_of).transpose()?;
            let fps = self.tracker.fps();
            let mounting = self.mounting.unwrap_or_default();
            let camera = pose.map(|p| CameraInMap::new(index, p, &mounting, self.camera.as_ref(), fps));
            let ego_yaw = ego_yaw.or_else(|| camera.and_then(|c| c.ego_yaw_since(self.camera.as_ref())));
            let tracker = &mut self.tracker;
            let mut timed_step = || {
                let started = Instant::now();
                let result = catch_unwind(AssertUnwindSafe(|| tracker.step(index, &detections, ego_yaw)));
                (result, started.elapsed())
            };
            let (stepped, took) =
                if detections.len() >= RELEASE_THE_GIL_FROM { py.detach(timed_step) } else { timed_step() };
            let mut step = match stepped {
                Ok(result) => result.map_err(value_error)?,
                Err(payload) => {
                    self.broken = true;
                    std::panic::resume_unwind(payload);
                }
            };
            if let Some(c) = &camera {
                c.place_all(&mut step, fps);
            }
            self.camera = camera;
            Ok(Frame { step, placed: camera.is_some(), step_seconds: took.as_secs_f64() })
        })
    }

    /// Frame width, pixels.
    #[getter]
    fn width(&self) -> f64 {
        self.tracker.frame().width
    }

    /// Frame height, pixels.
    #[getter]
    fn height(&self) -> f64 {
        self.tracker.frame().height
    }

    #[getter]
    fn fps(&self) -> f64 {
        self.tracker.fps()
    }

    /// The preset it was built from.
    #[getter]
    fn preset(&self) -> &str {
        &self.preset
    }

    /// Index of the last frame stepped, None before the first.
    #[getter]
    fn last_frame(&self) -> Option<u64> {
        self.tracker.last_frame()
    }

    /// Every setting it runs with, by name.
    #[getter]
    fn settings<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        py_of(py, &serde_json::to_value(self.tracker.config()).expect("a config serializes"))
    }

    /// The whole state, as plain Python values (the tracker's part is the
    /// checkpoint the service stores): `Tracker.from_state_dict` continues
    /// from it exactly as an uninterrupted run.
    fn state_dict<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.usable()?;
        guarded(|| py_of(py, &self.state_json()))
    }

    /// A tracker from what `state_dict` gave, checked as the service checks
    /// a stored checkpoint.
    #[staticmethod]
    fn from_state_dict(state: &Bound<'_, PyAny>) -> PyResult<Self> {
        guarded(|| {
            let value = json_of(state, "state")?;
            let field = |key: &str| value.get(key).cloned().unwrap_or(serde_json::Value::Null);
            if field("format") != serde_json::json!(1) {
                return Err(value_error("invalid state.format: must be 1 (a state_dict of this version)"));
            }
            let tracker: CoreTracker = serde_json::from_value(field("tracker"))
                .map_err(|e| value_error(format!("invalid state.tracker: {e}")))?;
            tracker.check_restored().map_err(value_error)?;
            let camera: Option<CameraInMap> = serde_json::from_value(field("camera"))
                .map_err(|e| value_error(format!("invalid state.camera: {e}")))?;
            if let Some(c) = &camera {
                c.check_restored("state.camera").map_err(value_error)?;
            }
            let mounting: Option<Mounting> = serde_json::from_value(field("mounting"))
                .map_err(|e| value_error(format!("invalid state.mounting: {e}")))?;
            if let Some(m) = &mounting {
                m.validate("state.mounting").map_err(value_error)?;
            }
            let preset = field("preset").as_str().unwrap_or("custom").to_string();
            Ok(Self { tracker, preset, mounting, camera, broken: false })
        })
    }

    /// Pickling and `copy.deepcopy` go through the state dict.
    fn __reduce__<'py>(slf: &Bound<'py, Self>) -> PyResult<(Bound<'py, PyAny>, (Bound<'py, PyAny>,))> {
        let py = slf.py();
        let restore = py.get_type::<PyTracker>().getattr("from_state_dict")?;
        // A step that released the interpreter still holds the tracker:
        // try_borrow answers that as an exception, where borrow would panic.
        let state = slf.try_borrow()?.state_dict(py)?;
        Ok((restore, (state,)))
    }

    fn __repr__(&self) -> String {
        let f = self.tracker.frame();
        format!(
            "Tracker(width={}, height={}, fps={}, preset={:?}, last_frame={:?})",
            f.width,
            f.height,
            self.tracker.fps(),
            self.preset,
            self.tracker.last_frame()
        )
    }
}

/// One frame's tracks, as arrays built when read (one row per confirmed
/// track, in the tracker's order).
#[pyclass(module = "cylindtrack._native", frozen)]
struct Frame {
    step: StepOutput,
    placed: bool,
    step_seconds: f64,
}

impl Frame {
    fn column<'py>(
        &self,
        py: Python<'py>,
        value: impl Fn(&cylindtrack_core::tracker::TrackOutput) -> f64,
    ) -> Bound<'py, PyArray1<f64>> {
        self.step.tracks.iter().map(value).collect::<Vec<f64>>().into_pyarray(py)
    }

    fn integers<'py>(
        &self,
        py: Python<'py>,
        value: impl Fn(&cylindtrack_core::tracker::TrackOutput) -> i64,
    ) -> Bound<'py, PyArray1<i64>> {
        self.step.tracks.iter().map(value).collect::<Vec<i64>>().into_pyarray(py)
    }

    fn matrix<'py, const C: usize>(
        &self,
        py: Python<'py>,
        row: impl Fn(&cylindtrack_core::tracker::TrackOutput) -> [f64; C],
    ) -> Bound<'py, PyArray2<f64>> {
        let values: Vec<f64> = self.step.tracks.iter().flat_map(row).collect();
        Array2::from_shape_vec((self.step.tracks.len(), C), values).expect("rows of C values").into_pyarray(py)
    }
}

#[pymethods]
impl Frame {
    /// The frame's index.
    #[getter]
    fn frame(&self) -> u64 {
        self.step.frame
    }

    /// How long the tracker's own step took, seconds (the rest of the
    /// call is the binding's: reading the array, building this object).
    #[getter]
    fn step_seconds(&self) -> f64 {
        self.step_seconds
    }

    /// Track ids, int64.
    #[getter]
    fn ids<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        self.integers(py, |t| t.id as i64)
    }

    /// `(M, 4)` boxes `x, y, w, h` of the posterior state, pixels; `x < 0`
    /// or `x + w > width` when the box runs over the seam.
    #[getter]
    fn boxes<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        self.matrix(py, |t| [t.bbox.x, t.bbox.y, t.bbox.w, t.bbox.h])
    }

    /// Score of each track's last detection.
    #[getter]
    fn scores<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        self.column(py, |t| t.score)
    }

    /// Class of each track's last detection that had one, -1 for none.
    #[getter]
    fn classes<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        self.integers(py, |t| t.class.unwrap_or(-1))
    }

    /// Longitude, radians in `[-pi, pi)`.
    #[getter]
    fn theta<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        self.column(py, |t| t.theta)
    }

    /// Filtered depth, NaN for a track that never saw one.
    #[getter]
    fn depth<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        self.column(py, |t| t.depth.unwrap_or(f64::NAN))
    }

    /// Filtered depth change per frame, NaN without depth.
    #[getter]
    fn depth_velocity<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<f64>> {
        self.column(py, |t| t.depth_velocity.unwrap_or(f64::NAN))
    }

    /// `(M, 8)` cylindrical states, columns as `STATE_COLUMNS`: theta,
    /// y_center, aspect, height, then their velocities per frame.
    #[getter]
    fn states<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray2<f64>> {
        self.matrix(py, |t| {
            [
                t.theta,
                t.y_center,
                t.aspect,
                t.height,
                t.theta_velocity,
                t.y_center_velocity,
                t.aspect_velocity,
                t.height_velocity,
            ]
        })
    }

    /// Frames since each track started.
    #[getter]
    fn ages<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        self.integers(py, |t| t.age as i64)
    }

    /// Detections each track has matched, its first included.
    #[getter]
    fn hits<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        self.integers(py, |t| t.hits as i64)
    }

    /// Row of the detection each track took this frame (boxmot's
    /// `det_ind`), -1 for none.
    #[getter]
    fn detection_index<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        self.integers(py, |t| t.detection.map_or(-1, |d| d as i64))
    }

    /// `(M, 4)` map positions and velocities `x, y, vx, vy` (metres,
    /// metres per second; NaN for a track without depth), or None for a
    /// frame without a pose.
    #[getter]
    fn map<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray2<f64>>> {
        self.placed.then(|| {
            self.matrix(py, |t| match t.map {
                Some(m) => [m.x, m.y, m.vx, m.vy],
                None => [f64::NAN; 4],
            })
        })
    }

    /// Ids of tracks that ended in this frame (each reported once).
    #[getter]
    fn removed<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<i64>> {
        self.step.removed.iter().map(|&id| id as i64).collect::<Vec<i64>>().into_pyarray(py)
    }

    /// The frame's rows in MOTChallenge form, as `cylindtrack track`
    /// writes them: `frame,id,x,y,w,h,score,-1,-1,-1`.
    fn to_mot(&self) -> String {
        let mut out = String::new();
        cylindtrack_eval::io::format_tracks(&mut out, &self.step);
        out
    }

    fn __len__(&self) -> usize {
        self.step.tracks.len()
    }

    fn __repr__(&self) -> String {
        format!(
            "Frame(frame={}, tracks={}, removed={})",
            self.step.frame,
            self.step.tracks.len(),
            self.step.removed.len()
        )
    }
}

/// Every preset's settings, by preset name.
#[pyfunction]
fn presets<'py>(py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
    let all: serde_json::Map<String, serde_json::Value> = Preset::ALL
        .iter()
        .map(|p| (p.name().to_string(), serde_json::to_value(p.config()).expect("a config serializes")))
        .collect();
    py_of(py, &serde_json::Value::Object(all))
}

/// Every setting: its kind, the values it takes and the paper's default.
#[pyfunction(name = "settings")]
fn setting_catalogue<'py>(py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
    let defaults = serde_json::to_value(TrackerConfig::default()).expect("a config serializes");
    let mut out = serde_json::Map::new();
    for s in settings() {
        let mut entry = match s.values {
            SettingValues::Number { low, high, low_open, nullable } => serde_json::json!({
                "kind": "number", "low": low, "high": high, "low_open": low_open, "nullable": nullable,
            }),
            SettingValues::Integer { low, high } => serde_json::json!({"kind": "integer", "low": low, "high": high}),
            SettingValues::Flag => serde_json::json!({"kind": "flag"}),
            SettingValues::Choice(words) => serde_json::json!({"kind": "choice", "choices": words}),
        };
        entry["default"] = defaults[s.name].clone();
        out.insert(s.name.to_string(), entry);
    }
    py_of(py, &serde_json::Value::Object(out))
}

/// Array rows as the MOTChallenge text the file readers take, each number
/// written so that it reads back to the same f64: an array and a file go
/// through one set of rules and errors.
fn rows_as_text(rows: &Array2<f64>) -> String {
    use std::fmt::Write as _;
    let mut text = String::with_capacity(rows.len() * 12);
    for row in rows.outer_iter() {
        for (k, v) in row.iter().enumerate() {
            let sep = if k == 0 { "" } else { "," };
            let _ = write!(text, "{sep}{v:?}");
        }
        text.push('\n');
    }
    text
}

/// One side of `evaluate`: a path (file or tree) or an array.
enum Source {
    Path(PathBuf),
    Rows(Array2<f64>),
}

fn source_of(py: Python<'_>, value: &Bound<'_, PyAny>, field: &str) -> PyResult<Source> {
    if let Ok(path) = value.extract::<PathBuf>() {
        return Ok(Source::Path(path));
    }
    Ok(Source::Rows(float_rows(py, value, field)?))
}

/// `evaluate` as `cylindtrack eval --json` prints it (the Python wrapper
/// parses the JSON).
#[pyfunction]
#[pyo3(signature = (gt, tracks, width = None, height = None, length = None, name = None, bcic_delta = 15, bcic_sweep = false, wrap_aware = false, preproc = None))]
#[allow(clippy::too_many_arguments)]
fn evaluate_json(
    py: Python<'_>,
    gt: &Bound<'_, PyAny>,
    tracks: &Bound<'_, PyAny>,
    width: Option<f64>,
    height: Option<f64>,
    length: Option<i64>,
    name: Option<&str>,
    bcic_delta: i64,
    bcic_sweep: bool,
    wrap_aware: bool,
    preproc: Option<&str>,
) -> PyResult<String> {
    guarded(|| {
        let non_negative = |v: i64, field: &str| -> PyResult<u64> {
            u64::try_from(v).map_err(|_| value_error(format!("invalid {field}: must be >= 0, got {v}")))
        };
        let length = length.map(|l| non_negative(l, "length")).transpose()?;
        let bcic_delta = non_negative(bcic_delta, "bcic_delta")?;
        let preproc = preproc.map(|p| p.parse::<Preproc>().map_err(value_error)).transpose()?;
        let options = EvalOptions {
            similarity: if wrap_aware { Similarity::WrapAware } else { Similarity::Planar },
            preproc,
            bcic: BcicParams::default().with_delta(bcic_delta),
            bcic_sweep: if bcic_sweep { bcic::SWEEP_DELTAS.to_vec() } else { Vec::new() },
        };
        let (gt, tracks) = (source_of(py, gt, "gt")?, source_of(py, tracks, "tracks")?);
        // As `eval`: a tracker file names its sequence.
        let name = match (name, &tracks) {
            (Some(name), _) => name.to_string(),
            (None, Source::Path(p)) => p.file_stem().map_or("sequence".into(), |s| s.to_string_lossy().into_owned()),
            (None, Source::Rows(_)) => "sequence".to_string(),
        };
        py.detach(move || -> PyResult<String> {
            let sequences: Vec<RawSequence> = match (&gt, &tracks) {
                (Source::Path(g), Source::Path(t)) if g.is_dir() => {
                    if width.is_some() || height.is_some() || length.is_some() {
                        return Err(value_error(
                            "invalid width/height/length: a MOTChallenge tree gives them in each seqinfo.ini",
                        ));
                    }
                    read_tree(g, t).map_err(value_error)?
                }
                _ => {
                    let (Some(w), Some(h)) = (width, height) else {
                        return Err(value_error("invalid width/height: required unless gt is a MOTChallenge tree"));
                    };
                    let frame = ErpFrame::new(w, h).map_err(value_error)?;
                    let read_gt = || match &gt {
                        Source::Path(p) => cylindtrack_eval::mot::read_gt(p),
                        Source::Rows(r) => parse_gt(&rows_as_text(r), Path::new("gt")),
                    };
                    let read_tracks = || match &tracks {
                        Source::Path(p) => cylindtrack_eval::mot::read_tracks(p),
                        Source::Rows(r) => parse_tracks(&rows_as_text(r), Path::new("tracks")),
                    };
                    // The two sides are read at once, as `eval` reads its files.
                    let (gt_rows, track_rows) = cylindtrack_eval::parallel::both(read_gt, read_tracks);
                    let (gt_rows, track_rows) = (gt_rows.map_err(value_error)?, track_rows.map_err(value_error)?);
                    let label = |s: &Source, fallback: &'static str| match s {
                        Source::Path(p) => p.clone(),
                        Source::Rows(_) => PathBuf::from(fallback),
                    };
                    let (gt_label, tracks_label) = (label(&gt, "gt"), label(&tracks, "tracks"));
                    vec![
                        RawSequence::from_rows(name, (&gt_label, gt_rows), (&tracks_label, track_rows), frame, length)
                            .map_err(value_error)?,
                    ]
                }
            };
            if sequences.iter().any(|s| s.name == "COMBINED") {
                return Err(value_error("invalid name: COMBINED is the combined row's name"));
            }
            let metrics = sequences
                .iter()
                .map(|raw| evaluate_raw(raw, &options))
                .collect::<Result<Vec<_>, _>>()
                .map_err(value_error)?;
            let combined = combine("COMBINED", &metrics);
            Ok(report_json(&metrics, &combined))
        })
    })
}

/// Panics on purpose, so that a test can see a panic arrive as a
/// `RuntimeError` (the same guard wraps every entry point).
#[pyfunction]
fn _panic_for_test() -> PyResult<()> {
    guarded(|| panic!("provoked by _panic_for_test"))
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyTracker>()?;
    m.add_class::<Frame>()?;
    m.add_function(wrap_pyfunction!(presets, m)?)?;
    m.add_function(wrap_pyfunction!(setting_catalogue, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate_json, m)?)?;
    m.add_function(wrap_pyfunction!(_panic_for_test, m)?)?;
    m.add("STATE_COLUMNS", STATE_COLUMNS.to_vec())?;
    m.add("DEFAULT_PRESET", Preset::DEFAULT.name())?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
